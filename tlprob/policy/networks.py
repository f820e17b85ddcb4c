"""Human policy networks: a double-stacked LSTM over the HV state, the context, and an MLP or MDN head.

One class serves the paper's eight models: context variant (All, NoFV, NoTL, NoFVTL) x head
(``deterministic``: the most probable acceleration, f_d; ``mdn``: a K-component Gaussian mixture,
f_p). The LSTM reads the HV's 2 s history ``[d, v]`` and then keeps reading the states of the
rollout, one step at a time (its state carries forward, see :meth:`PolicyNet.step`), so a 25-step
rollout costs 25 LSTM steps instead of 25 re-encodings of a sliding 2 s window.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import pyro.distributions as dist
import torch
from torch import nn
from torch.nn import functional as F

from tlprob.policy.distributions import GaussianMixture
from tlprob.policy.features import Normaliser, Variant, context_size

HEADS = ("det", "mdn")
#: Values of the intent input (:attr:`PolicyConfig.intent`): the driver will stop, or go; 0 is no intent drawn.
INTENT_STOP, INTENT_GO = 1.0, -1.0


@dataclass(frozen=True)
class PolicyConfig:
    """Architecture of a policy network.

    Attributes:
        variant: context variant, one of All, NoFV, NoTL, NoFVTL.
        head: ``"det"``, deterministic (MLP -> acceleration), or ``"mdn"`` (mixture density network).
        components: mixture components K of the MDN head.
        lstm_hidden: hidden units of each of the two LSTM layers.
        mlp_hidden: hidden units of the two MLP layers after the concatenation with the context.
        scale_floor: smallest standard deviation of a mixture component, m/s² (keeps the
            likelihood finite where accelerations are exactly 0, e.g. standing vehicles).
        intent: the head reads the driver's pass/stop intent, one input after the context
            (:data:`INTENT_STOP`, :data:`INTENT_GO`, or 0 where none is drawn: a driver not deciding at a
            yellow light at t0). Only the TL-aware MDNs have it (:meth:`shipped`).
    """

    variant: str = "All"
    head: str = "mdn"
    components: int = 3
    lstm_hidden: int = 24
    mlp_hidden: int = 48
    scale_floor: float = 0.05
    intent: bool = False

    @classmethod
    def shipped(cls, variant: str, head: str) -> PolicyConfig:
        """The architecture ``tlprob train`` gives ``head`` x ``variant``: the defaults, with the intent input
        for the MDNs that read the signal (the decision model's prior draws their intent)."""
        return cls(variant=variant, head=head, intent=head == "mdn" and Variant.of(variant).reads_tl)

    def __post_init__(self) -> None:
        Variant.of(self.variant)
        if self.head not in HEADS:
            raise ValueError(f"The 'head' parameter of PolicyConfig must be one of {HEADS}. Got {self.head!r} instead.")
        if self.components < 1 or (self.head == "mdn" and self.components < 2):
            raise ValueError(
                f"The 'components' parameter of PolicyConfig must be >= 2 for an MDN. Got {self.components!r} instead."
            )
        if self.intent and not (self.head == "mdn" and Variant.of(self.variant).reads_tl):
            raise ValueError(
                "The 'intent' parameter of PolicyConfig is for MDNs of a variant that reads the signal (All, NoFV). "
                f"Got intent for {self.head}_{self.variant} instead."
            )
        if not self.scale_floor > 0:
            raise ValueError(
                f"The 'scale_floor' parameter of PolicyConfig must be > 0. Got {self.scale_floor!r} instead."
            )

    @property
    def name(self) -> str:
        """File stem, e.g. ``mdn_NoFV``."""
        return f"{self.head}_{self.variant}"

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields; ``PolicyConfig(**d)`` is the inverse."""
        return asdict(self)


class PolicyNet(nn.Module):
    """f_d or f_p: ``(history of [d, v], context C_t) -> acceleration (distribution)``, SI units out.

    Args:
        config: architecture.
        normaliser: input and output standardisation (fitted on training data).
    """

    def __init__(self, config: PolicyConfig, normaliser: Normaliser):
        super().__init__()
        self.config, self.normaliser = config, normaliser
        self.lstm = nn.LSTM(2, config.lstm_hidden, num_layers=2, batch_first=True)
        n_out = 3 * config.components if config.head == "mdn" else 1
        self.mlp = nn.Sequential(
            nn.Linear(config.lstm_hidden + context_size(config.variant) + config.intent, config.mlp_hidden),
            nn.SiLU(),
            nn.Linear(config.mlp_hidden, config.mlp_hidden),
            nn.SiLU(),
            nn.Linear(config.mlp_hidden, n_out),
        )

    # ---------------------------------------------------------------- encoder
    def encode(self, states: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """Read a whole sequence of normalised states ``(B, T, 2)``.

        Returns:
            ``(outputs, (h, c))``: top-layer outputs ``(B, T, H)`` and the final LSTM state
            ``(2, B, H)`` each.
        """
        return self.lstm(states)

    def fused_lstm(self, raw_state: bool = False) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer ``(W, b)`` with ``W = [W_ih, W_hh]ᵀ`` and ``b = b_ih + b_hh``, the cell-gate block
        doubled: one matrix product and one sigmoid per layer and step, since ``tanh(x) = 2σ(2x) - 1``.
        Compute once per rollout and pass to :meth:`step`. With ``raw_state`` the first layer reads
        ``[d (m), v (m/s)]`` as they are: the state normalisation is folded into its weights."""
        H = self.config.lstm_hidden
        scale = torch.ones(4 * H)
        scale[2 * H : 3 * H] = 2.0
        layers = [
            (
                torch.cat([getattr(self.lstm, f"weight_ih_l{k}"), getattr(self.lstm, f"weight_hh_l{k}")], 1).T * scale,
                (getattr(self.lstm, f"bias_ih_l{k}") + getattr(self.lstm, f"bias_hh_l{k}")) * scale,
            )
            for k in range(2)
        ]
        if raw_state:
            n = self.normaliser
            W, b = layers[0]
            std, mean = torch.tensor([[n.d_std], [n.v_std]]), torch.tensor([[n.d_mean], [n.v_mean]])
            layers[0] = (torch.cat([W[:2] / std, W[2:]]), b - (W[:2] * mean / std).sum(0))
        return layers

    def step(self, state: torch.Tensor, hc, fused: list[tuple[torch.Tensor, torch.Tensor]] | None = None):
        """Advance the LSTM by one normalised state ``(..., 2)``; ``hc`` is ``(h, c)``, each indexable by
        layer (a ``(2, ..., H)`` tensor or a pair of ``(..., H)`` tensors).

        The same equations as ``nn.LSTM`` (gate order i, f, g, o), for any leading batch shape
        (particles x vehicles), so that rollouts need no reshaping.

        Returns:
            ``(top, (h, c))``: the top layer's output ``(..., H)`` and the new state, a pair of lists.
        """
        h_prev, c_prev = hc
        x = state
        hs, cs = [], []
        H = self.config.lstm_hidden
        for layer, (W, b) in enumerate(fused or self.fused_lstm()):
            gates = torch.addmm(b, torch.cat([x, h_prev[layer]], -1).reshape(-1, W.shape[0]), W).reshape(
                x.shape[:-1] + (4 * H,)
            )
            act = torch.sigmoid(gates)  # σ(i), σ(f), σ(2g), σ(o)
            i = act[..., :H]  # c = f·c + i·tanh(g), tanh(g) = 2σ(2g) - 1
            c = torch.addcmul(act[..., H : 2 * H] * c_prev[layer], i, act[..., 2 * H : 3 * H], value=2.0) - i
            h = act[..., 3 * H :] * torch.tanh(c)
            hs.append(h)
            cs.append(c)
            x = h
        return x, (hs, cs)

    # ---------------------------------------------------------------- heads
    def head(
        self, h: torch.Tensor, context: torch.Tensor | None = None, projected: torch.Tensor | None = None, weights=None
    ) -> dict[str, torch.Tensor]:
        """Head outputs in SI units from top-layer LSTM outputs ``(..., H)`` and context ``(..., C)``.

        A rollout may pass ``projected`` instead of ``context``: the context's share of the first layer
        (:meth:`project_context`, bias included), computed once for the parts known in advance, and
        ``weights`` (:meth:`head_weights`) fetched once.

        Returns:
            MDN: ``logits``, ``loc`` (m/s²), ``scale`` (m/s²), each ``(..., K)``;
            deterministic: ``accel`` ``(...)``, m/s².
        """
        (w1, b1), (w2, b2), (w3, b3) = weights or self._head_weights()
        if projected is None:
            z = F.linear(torch.cat([h, context], dim=-1), w1, b1)
        else:
            z = F.linear(h, w1[:, : self.config.lstm_hidden]) + projected
        z = F.silu(F.linear(F.silu(z), w2, b2))
        out = F.linear(z, w3, b3)  # the output standardisation is folded into (w3, b3)
        if self.config.head == "det":
            return {"accel": out[..., 0]}
        logits, loc, raw_scale = out.chunk(3, dim=-1)
        return {
            "logits": logits,
            "loc": loc,
            "scale": self.config.scale_floor + self.normaliser.a_std * F.softplus(raw_scale),
        }

    def project_context(self, context: torch.Tensor, first: int = 0, bias: bool = True, weights=None) -> torch.Tensor:
        """The share ``(..., mlp_hidden)`` of context features ``first .. first + C`` (``context`` is
        ``(..., C)``) in the head's first layer, with its bias if ``bias``: the sum of the shares of all
        features (one bias) is what :meth:`head` takes as ``projected``. ``weights``: :meth:`head_weights`,
        when a rollout has them at hand."""
        w1, b1 = (weights or self._head_weights())[0]
        start = self.config.lstm_hidden + first
        return F.linear(context, w1[:, start : start + context.shape[-1]], b1 if bias else None)

    def intent_share(self, intent: torch.Tensor, weights=None) -> torch.Tensor:
        """The share ``(..., mlp_hidden)`` of the intent input ``intent`` (``(...)``; see
        :attr:`PolicyConfig.intent`) in the head's first layer, no bias; zeros for a net without it."""
        if not self.config.intent:
            return intent.new_zeros(intent.shape + (self.config.mlp_hidden,))
        return self.project_context(
            intent.unsqueeze(-1), first=context_size(self.config.variant), bias=False, weights=weights
        )

    def head_weights(self):
        """The head's layers ``((w1, b1), (w2, b2), (w3, b3))`` with the action de-standardisation folded in."""
        return self._head_weights()

    def _head_weights(self):
        """The MLP's layers, the de-standardisation of the action ``a = a_mean + a_std·(W x + b)``
        folded into the last layer's rows of the most probable action (MLP) or component means (MDN).
        Outside autograd the result is cached until the weights change."""
        lin = [m for m in self.mlp if isinstance(m, nn.Linear)]
        params = list(self.mlp.parameters())
        cacheable = not torch.is_grad_enabled() and not any(p.is_inference() for p in params)
        key = tuple(p._version for p in params) if cacheable else None
        cache = getattr(self, "_head_cache", None)
        if cacheable and cache is not None and cache[0] == key:
            return cache[1]
        n = self.normaliser
        w3, b3 = lin[2].weight, lin[2].bias
        if self.config.head == "det":
            w3, b3 = n.a_std * w3, n.a_std * b3 + n.a_mean
        else:
            K = self.config.components
            gain = torch.ones(3 * K)
            gain[K : 2 * K] = n.a_std
            shift = torch.zeros(3 * K)
            shift[K : 2 * K] = n.a_mean
            w3, b3 = w3 * gain[:, None], b3 * gain + shift
        weights = ((lin[0].weight, lin[0].bias), (lin[1].weight, lin[1].bias), (w3, b3))
        if cacheable:
            self._head_cache = (key, weights)
        return weights

    def distribution(
        self, h: torch.Tensor, context: torch.Tensor | None = None, projected: torch.Tensor | None = None, weights=None
    ) -> dist.Distribution:
        """The action prior: a Gaussian mixture (MDN) or a point mass at the most probable action (MLP);
        arguments as for :meth:`head`."""
        out = self.head(h, context, projected, weights)
        if self.config.head == "det":
            return dist.Delta(out["accel"])
        return GaussianMixture(out["logits"], out["loc"], out["scale"])

    def log_prob(self, h: torch.Tensor, context: torch.Tensor, accel: torch.Tensor) -> torch.Tensor:
        """log p(accel | h, context), stable (log-sum-exp), ``(...)``; MDN heads only."""
        return self.distribution(h, context).log_prob(accel)

    def mean_action(self, h: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """The most probable (MLP) or mean (MDN) acceleration, m/s²."""
        out = self.head(h, context)
        if self.config.head == "det":
            return out["accel"]
        return (F.softmax(out["logits"], dim=-1) * out["loc"]).sum(-1)
