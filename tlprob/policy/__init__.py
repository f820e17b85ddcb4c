"""Human policy models: features and context variants, networks (LSTM + MLP / MDN), model files."""

from importlib import resources
from pathlib import Path

from tlprob.policy.features import VARIANTS, Normaliser
from tlprob.policy.modelfile import load_policy, save_policy
from tlprob.policy.networks import PolicyConfig, PolicyNet


def default_models_dir() -> Path:
    """Where the pretrained models that ship with tlprob live (``make models`` rebuilds them)."""
    return Path(str(resources.files("tlprob") / "assets" / "models"))


__all__ = ["Normaliser", "PolicyConfig", "PolicyNet", "VARIANTS", "default_models_dir", "load_policy", "save_policy"]
