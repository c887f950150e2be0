"""Networks: IONext and its baselines, the shared velocity + covariance head, losses.

``network`` never imports ``filter`` (and vice versa); the filter sees a model only as a
callable mapping IMU windows to ``{"v_mean", "log_var"[, "chol"]}``.
"""

from network.registry import ModelInfo, build_model, get_config, list_models, model_info, register_model

__all__ = ["ModelInfo", "build_model", "get_config", "list_models", "model_info", "register_model"]
