"""The decentralized load estimator (docs/algorithm.md, 11 stages): pure, transport-free."""

from agents.estimator.agent import AgentEstimator
from agents.estimator.config import DEFAULT, PRESETS, THESIS, EstimatorConfig, preset
from agents.estimator.messages import Estimate, Measurement, Share

__all__ = [
    "DEFAULT",
    "PRESETS",
    "THESIS",
    "AgentEstimator",
    "Estimate",
    "EstimatorConfig",
    "Measurement",
    "Share",
    "preset",
]
