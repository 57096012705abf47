"""The toy capacity study: Waymo Motion scenarios -> noisy ego-centric BEV -> temporal CNN + MLP of width W.

Modules: :mod:`~tsfreq.training.toy.scenario` (read/write ``Scenario`` records),
:mod:`~tsfreq.training.toy.synthetic` (native-format synthetic scenarios),
:mod:`~tsfreq.training.toy.raster` (BEV rendering and render-space noise),
:mod:`~tsfreq.training.toy.model` (the network) and :mod:`~tsfreq.training.toy.study`
(sampling, rendering and the sweep through the harness). Importing the package
registers the model ``toy-bev`` with presets ``w16``, ``w48`` and ``w64``.
"""

from __future__ import annotations

from tsfreq.training.harness import registry
from tsfreq.training.harness.evaluation import register_kinematics
from tsfreq.training.toy.model import ToyBEVNet, toy_kinematics, toy_loss

PRESETS: dict[str, dict[str, int]] = {f"w{w}": {"width": w} for w in (16, 48, 64)}

SPEC = registry.register(registry.ModelSpec(
    name="toy-bev",
    contract="toy-bev",
    factory=ToyBEVNet,
    loss=toy_loss,
    presets=PRESETS,
    description="toy temporal CNN + MLP on two noisy BEV frames and the ego history (tsfreq toy)",
))
register_kinematics("toy-bev", toy_kinematics)
