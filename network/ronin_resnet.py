"""RoNIN ResNet1D (Herath et al., ICRA 2020; ``Sachini/ronin`` ``model_resnet1d.py``) on the shared head.

RoNIN's ResNet1D and TLIO's (:mod:`network.resnet_tlio`) are the same network up to the output
layer, layer for layer (TLIO took its backbone from RoNIN)::

    stem    Conv1d(6, 64, k=7, s=2, p=3, no bias) -> BN -> ReLU -> MaxPool(k=3, s=2, p=1)
    groups  BasicBlock1D x [2, 2, 2, 2], planes 64-128-256-512, strides 1, 2, 2, 2
    output  FCOutputModule: Conv1d(512, 128, 1, no bias) -> BN -> flatten 128 * 7
            -> Linear 512 -> ReLU -> Dropout 0.5 -> Linear 512 -> ReLU -> Dropout 0.5 -> Linear(512, 2)

with the same initialisation (Kaiming-normal fan_out convolutions, BN 1 / 0, Linear N(0, 0.01)).
RoNIN's last layer is one ``Linear(512, 2)``: the horizontal velocity in the heading-agnostic
frame, trained with MSE (4,634,882 parameters, the paper's "4.6 M"). Here the shared head's two
``Linear(512, 3)`` (3-D velocity + log-variance) replace it: 4,636,934 parameters with the
diagonal head (+2,052). The module is :class:`network.resnet_tlio.ResNetTLIO`; the two names
differ in their published training recipes (``configs/models/ronin_resnet.yaml``, batch 128, MSE
only, vs TLIO's NLL schedule).
"""

from __future__ import annotations

from network.heads import parameters_outside_head
from network.resnet_tlio import ResNetTLIO, ResNetTLIOConfig

RoninResNetConfig = ResNetTLIOConfig
"""RoNIN's hyper-parameters are TLIO's defaults (window 200 -> T' = 7, fc 512, dropout 0.5)."""

RONIN_OUTPUTS = 2
"""RoNIN's output: horizontal velocity (vx, vy)."""


def ronin_resnet(config: ResNetTLIOConfig | None = None) -> ResNetTLIO:
    """RoNIN ResNet1D with the shared velocity head."""
    return ResNetTLIO(config if config is not None else RoninResNetConfig())


def published_parameters(model: ResNetTLIO) -> int:
    """Parameters of the same network with RoNIN's single ``Linear(fc_dim, 2)`` output instead of
    the shared head (4,634,882 for the defaults)."""
    return parameters_outside_head(model) + model.feature_dim * RONIN_OUTPUTS + RONIN_OUTPUTS
