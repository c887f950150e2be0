"""lio: learned inertial odometry (IONext) with error-state EKF and gtsam smoother fusion.

The core (``lio.geometry``, ``lio.data``, ``lio.metrics``) depends on numpy/scipy/h5py
only; ``network`` and ``filter`` build on it, and the top floor (pipeline, evaluation,
visualisation, CLI) builds on all three.
"""

from lio.errors import LioError

__version__ = "0.1.0"
GRAVITY_M_S2 = 9.81
"""Default local gravity magnitude (the filters' and the simulator's); the world gravity vector is
``[0, 0, -GRAVITY_M_S2]``."""
STANDARD_GRAVITY_M_S2 = 9.80665
"""Standard gravity g0, the unit ``g`` of sensor data sheets and loggers (a conversion factor, not a model)."""

__all__ = ["LioError", "GRAVITY_M_S2", "STANDARD_GRAVITY_M_S2", "__version__"]
