"""A Gaussian mixture over one variable, lean enough to sample at every step of a rollout.

Pyro's ``MixtureSameFamily(Categorical, Normal)`` is the same distribution; this one samples the
component by the Gumbel-max trick on the logits and does the log-density by log-sum-exp, without
the validation and reshaping a general mixture needs.
"""

from __future__ import annotations

import math

import torch
from pyro.distributions import TorchDistribution
from torch.distributions import constraints


class GaussianMixture(TorchDistribution):
    """``p(x) = Σ_k w_k N(x; loc_k, scale_k²)`` with ``w = softmax(logits)``; parameters ``(..., K)``."""

    arg_constraints = {
        "logits": constraints.real_vector,
        "loc": constraints.real_vector,
        "scale": constraints.independent(constraints.positive, 1),
    }
    support = constraints.real
    has_rsample = False

    def __init__(self, logits: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, validate_args=None):
        self.logits, self.loc, self.scale = logits, loc, scale
        super().__init__(batch_shape=logits.shape[:-1], event_shape=torch.Size(), validate_args=validate_args)

    @property
    def weights(self) -> torch.Tensor:
        """Mixture weights ``softmax(logits)``, ``(..., K)``."""
        return torch.softmax(self.logits, -1)

    @property
    def mean(self) -> torch.Tensor:
        """Mixture mean ``Σ_k w_k loc_k``, of shape ``batch_shape``."""
        return (self.weights * self.loc).sum(-1)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """Log-density of ``value`` (broadcast against ``batch_shape``), log-sum-exp over the K components."""
        z = (value.unsqueeze(-1) - self.loc) / self.scale
        comp = -0.5 * z * z - torch.log(self.scale) - 0.5 * math.log(2 * math.pi)
        return torch.logsumexp(torch.log_softmax(self.logits, -1) + comp, -1)

    @staticmethod
    def noise(
        shape: torch.Size, components: int, dtype: torch.dtype = torch.float32
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The random numbers of one draw of ``shape``: uniforms ``shape + (K,)`` for the Gumbel-max
        choice of the component (kept off 0) and standard normals ``shape``, drawn in this order."""
        u = torch.rand(tuple(shape) + (components,), dtype=dtype).clamp_(min=1e-12)
        return u, torch.randn(shape, dtype=dtype)

    def sample(self, sample_shape: torch.Size = torch.Size()) -> torch.Tensor:
        """Component by the Gumbel-max trick on the logits, then a normal draw of that component."""
        shape = torch.Size(sample_shape) + self.batch_shape
        K = self.logits.shape[-1:]
        u, eps = self.noise(shape, K[0], self.logits.dtype)
        k = torch.argmax(self.logits - torch.log(-torch.log(u)), -1, keepdim=True)
        loc = torch.gather(self.loc.expand(shape + K), -1, k)[..., 0]
        scale = torch.gather(self.scale.expand(shape + K), -1, k)[..., 0]
        return loc + scale * eps

    def expand(self, batch_shape, _instance=None):
        """The same mixture with its parameters expanded to ``batch_shape + (K,)``; ``_instance`` is ignored."""
        batch_shape = torch.Size(batch_shape)
        K = self.logits.shape[-1:]
        return GaussianMixture(
            self.logits.expand(batch_shape + K), self.loc.expand(batch_shape + K), self.scale.expand(batch_shape + K)
        )
