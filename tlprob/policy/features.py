"""Policy inputs: the HV state the LSTM reads and the context C_t, with the ablation variants.

The LSTM reads the HV state ``[d, v]`` (standardised). The context at each step is, for variant
``All`` (the paper's C_t = [X_FV, X_TL, TOD]):

===========================  ==  =======================================================
feature                      n   encoding
===========================  ==  =======================================================
front vehicle (FV)           3   present flag; standardised range and range rate, 0 when absent
traffic light (TL)           5   one-hot G/Y/R; standardised elapsed time (capped); no-data flag
time of day (TOD)            2   sin and cos of 2π·tod/24
===========================  ==  =======================================================

An absent FV is the flag plus zeros, never a magic gap; a phase without V2I data is the flag plus
zeros. Variants drop blocks: ``NoFV`` (TL, TOD), ``NoTL`` (FV, TOD), ``NoFVTL`` (TOD).
The normaliser is fitted on training data and saved with the model.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from tlprob.data.schema import Phase

VARIANTS = ("All", "NoFV", "NoTL", "NoFVTL")
#: Elapsed time in a phase is capped here before standardising, s.
ELAPSED_CAP = 120.0


def variant_blocks(variant: str) -> tuple[bool, bool]:
    """``(uses_fv, uses_tl)`` of a context variant."""
    if variant not in VARIANTS:
        raise ValueError(f"The 'variant' parameter must be one of {VARIANTS}. Got {variant!r} instead.")
    return variant in ("All", "NoTL"), variant in ("All", "NoFV")


def context_size(variant: str) -> int:
    """Number of context features C of ``variant``: FV 3, TL 5 (where used) plus TOD 2; ValueError if unknown."""
    uses_fv, uses_tl = variant_blocks(variant)
    return 3 * uses_fv + 5 * uses_tl + 2


@dataclass(frozen=True)
class Normaliser:
    """Means and standard deviations of the raw inputs (SI units), fitted on training data."""

    d_mean: float
    d_std: float
    v_mean: float
    v_std: float
    r_mean: float
    r_std: float
    rr_mean: float
    rr_std: float
    elapsed_mean: float
    elapsed_std: float
    a_mean: float
    a_std: float

    @classmethod
    def fit(cls, d, v, fv_range, fv_range_rate, tl_elapsed, accel) -> "Normaliser":
        """Fit on arrays of any shape (NaN ignored: absent FVs, phases without data)."""
        def ms(x):
            x = np.asarray(x, float)
            x = x[np.isfinite(x)]
            return float(x.mean()), float(max(x.std(), 1e-3))

        d_m, d_s = ms(d)
        v_m, v_s = ms(v)
        r_m, r_s = ms(fv_range)
        rr_m, rr_s = ms(fv_range_rate)
        e_m, e_s = ms(np.minimum(tl_elapsed, ELAPSED_CAP))
        a_m, a_s = ms(accel)
        return cls(d_m, d_s, v_m, v_s, r_m, r_s, rr_m, rr_s, e_m, e_s, a_m, a_s)

    def to_dict(self) -> dict:
        """JSON-ready dict of the means and standard deviations; ``Normaliser(**d)`` is the inverse."""
        return asdict(self)

    def state(self, d: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """LSTM input ``(..., 2)`` from distance to the stop line (m) and speed (m/s)."""
        return torch.stack([(d - self.d_mean) / self.d_std, (v - self.v_mean) / self.v_std], dim=-1)

    def context(self, variant: str, fv_present: torch.Tensor, fv_range: torch.Tensor, fv_range_rate: torch.Tensor,
                tl_phase: torch.Tensor, tl_elapsed: torch.Tensor, tod: torch.Tensor) -> torch.Tensor:
        """Context features ``(..., context_size(variant))``; inputs broadcast to one shape (phase as
        int codes, NaN range/elapsed where absent or without data). The FV block comes first."""
        fv_present, fv_range, fv_range_rate, tl_phase, tl_elapsed, tod = torch.broadcast_tensors(
            fv_present, fv_range, fv_range_rate, tl_phase, tl_elapsed, tod)
        return torch.cat([self.context_fv(variant, fv_present, fv_range, fv_range_rate),
                          self.context_static(variant, tl_phase, tl_elapsed, tod)], dim=-1)

    def context_fv(self, variant: str, fv_present: torch.Tensor, fv_range: torch.Tensor, fv_range_rate: torch.Tensor) -> torch.Tensor:
        """The FV block of the context ``(..., 3)`` (``(..., 0)`` for variants without it)."""
        uses_fv, _ = variant_blocks(variant)
        if not uses_fv:
            return fv_range.new_zeros(fv_range.shape + (0,))
        p = fv_present.to(fv_range.dtype)
        r = torch.where(fv_present, (fv_range - self.r_mean) / self.r_std, torch.zeros_like(fv_range))
        rr = torch.where(fv_present, (fv_range_rate - self.rr_mean) / self.rr_std, torch.zeros_like(fv_range_rate))
        return torch.stack([p, r, rr], dim=-1)

    def context_static(self, variant: str, tl_phase: torch.Tensor, tl_elapsed: torch.Tensor, tod: torch.Tensor) -> torch.Tensor:
        """The TL and TOD blocks ``(..., 5 + 2)`` or ``(..., 2)``: known in advance over a whole
        forecast (through V2I), so a rollout computes them once, not at every step."""
        _, uses_tl = variant_blocks(variant)
        tl_phase, tl_elapsed, tod = torch.broadcast_tensors(tl_phase, tl_elapsed, tod)
        parts = []
        if uses_tl:
            known = tl_phase <= int(Phase.R)
            onehot = [(tl_phase == int(ph)).to(tl_elapsed.dtype) for ph in Phase.known()]
            el = torch.where(known, (torch.clamp(tl_elapsed, max=ELAPSED_CAP) - self.elapsed_mean) / self.elapsed_std,
                             torch.zeros_like(tl_elapsed))
            parts += onehot + [el, (~known).to(tl_elapsed.dtype)]
        angle = 2 * np.pi * tod / 24.0
        parts += [torch.sin(angle), torch.cos(angle)]
        return torch.stack(parts, dim=-1)
