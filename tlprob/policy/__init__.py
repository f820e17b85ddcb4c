"""Human policy models: features and context variants, networks (LSTM + MLP / MDN), model files.

* :data:`VARIANTS`: the paper's context variants (All, NoFV, NoTL, NoFVTL); :class:`Normaliser`, the
  feature standardisation stored with each model.
* :class:`PolicyNet` / :class:`PolicyConfig`: the double-stacked LSTM with a deterministic (f_d) or a
  mixture-density head; :class:`GaussianMixture`, the MDN's action distribution (m/s²).
* :func:`load_policy`, :func:`save_policy`: model files; :func:`default_models_dir`, the shipped ones.
* :class:`StopDecisionModel`: the logistic yellow-light decision model (``decision.json``).
"""

from importlib import resources
from pathlib import Path

from tlprob.policy.decision import StopDecisionModel
from tlprob.policy.distributions import GaussianMixture
from tlprob.policy.features import VARIANTS, Normaliser
from tlprob.policy.modelfile import load_policy, save_policy
from tlprob.policy.networks import PolicyConfig, PolicyNet
from tlprob.policy.ood import OOD_THRESHOLD, OODModel


def default_models_dir() -> Path:
    """Where the pretrained models that ship with tlprob live (``make models`` rebuilds them)."""
    return Path(str(resources.files("tlprob") / "assets" / "models"))


__all__ = [
    "GaussianMixture",
    "Normaliser",
    "OOD_THRESHOLD",
    "OODModel",
    "PolicyConfig",
    "PolicyNet",
    "StopDecisionModel",
    "VARIANTS",
    "default_models_dir",
    "load_policy",
    "save_policy",
]
