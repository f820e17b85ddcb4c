"""Policy inputs: the HV state the LSTM reads and the context C_t, with the ablation variants.

The LSTM reads the HV state ``[d, v]`` (standardised). The context at each step is, for variant
``All`` (the paper's C_t = [X_FV, X_TL, TOD], plus the stop-line block):

===========================  ==  =======================================================
feature                      n   encoding
===========================  ==  =======================================================
front vehicle (FV)           3   present flag; standardised range and range rate, 0 when absent
stop line (SL)               1   deceleration needed to stop at the line, v²/(2d), capped at
                                 ``A_REQ_CAP`` and divided by it; 0 behind the line
                                 (:func:`tlprob.dynamics.stop_line_need`)
traffic light (TL)           6   one-hot G/Y/R; standardised elapsed time (capped); no-data flag;
                                 behind-the-line flag
time of day (TOD)            2   sin and cos of 2π·tod/24
===========================  ==  =======================================================

An absent FV is the flag plus zeros, never a magic gap; a phase without V2I data is the flag plus
zeros. Once the vehicle has crossed its stop line (``d <= BEHIND_LINE = 0``) the signal is behind it
and no longer governs it: the TL block is then the behind-the-line flag plus zeros, whatever the
phase.

The stop-line block is a function of ``[d, v]``, which the LSTM reads anyway; it makes explicit
what the dilemma zone turns on: whether the vehicle *can* still stop. It is the HV's own state, not
the signal's, so every variant has it and the ablation still removes only the FV and TL blocks:
``NoFV`` (SL, TL, TOD), ``NoTL`` (FV, SL, TOD), ``NoFVTL`` (SL, TOD). The FV and SL blocks change
along a rollout with the states (the *dynamic* columns, first); TL and TOD are known in advance
through V2I (the *static* ones). The normaliser is fitted on training data and saved with the model.
Why these encodings: ``docs/design/model.md``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import StrEnum

import numpy as np
import torch

from tlprob.data.schema import Phase
from tlprob.dynamics import select_behind_line, stop_line_need


class Variant(StrEnum):
    """A context variant of the policies (the paper's four): which optional blocks its context holds.

    A ``StrEnum``: each member equals its name as written in configs, files and the CLI (``"All"``).
    """

    ALL = "All"
    NO_FV = "NoFV"
    NO_TL = "NoTL"
    NO_FV_TL = "NoFVTL"

    @classmethod
    def of(cls, name: str) -> Variant:
        """The variant called ``name``; ValueError for any other name."""
        try:
            return cls(name)
        except ValueError:
            raise ValueError(f"The 'variant' parameter must be one of {VARIANTS}. Got {name!r} instead.") from None

    @property
    def reads_fv(self) -> bool:
        """The context holds the front-vehicle block."""
        return self in (Variant.ALL, Variant.NO_TL)

    @property
    def reads_tl(self) -> bool:
        """The context holds the traffic-light block."""
        return self in (Variant.ALL, Variant.NO_FV)


#: The variants' names, in the paper's order.
VARIANTS: tuple[str, ...] = tuple(v.value for v in Variant)
#: Elapsed time in a phase is capped here before standardising, s.
ELAPSED_CAP = 120.0
#: Size of the TL block of the context: G, Y, R, elapsed, no-data flag, behind-the-line flag.
TL_FEATURES = 6
#: A red light that began less than this long ago, s, still counts as a signal change
#: (:meth:`Normaliser.signal_change`): the steps right after yellow, where stopping drivers finish braking.
RED_ONSET_S = 5.0


def dynamic_size(variant: str) -> int:
    """Number of dynamic context features (FV 3 where used, SL 1), the first columns of the context."""
    return 3 * Variant.of(variant).reads_fv + 1


def context_size(variant: str) -> int:
    """Number of context features C of ``variant``: FV 3 and TL 6 where used, SL 1 and TOD 2; ValueError if unknown."""
    return dynamic_size(variant) + TL_FEATURES * Variant.of(variant).reads_tl + 2


@dataclass(frozen=True)
class Normaliser:
    """Means and standard deviations of the raw inputs (SI units), fitted on training data, and
    ``v_max``, the fastest speed of that data (m/s): a rollout never accelerates a vehicle past it
    (:func:`tlprob.dynamics.kinematics`), since a policy read beyond its data extrapolates its
    actions without bound. ``inf`` (a model file without it): no such bound.
    """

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
    v_max: float = math.inf

    @classmethod
    def fit(cls, d, v, fv_range, fv_range_rate, tl_elapsed, accel, v_max: float | None = None) -> Normaliser:
        """Fit on arrays of any shape (NaN ignored: absent FVs, phases without data); ``v_max`` (m/s)
        defaults to the largest finite ``v``."""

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
        if v_max is None:
            v = np.asarray(v, float)
            v_max = float(v[np.isfinite(v)].max())
        return cls(d_m, d_s, v_m, v_s, r_m, r_s, rr_m, rr_s, e_m, e_s, a_m, a_s, float(v_max))

    def to_dict(self) -> dict:
        """JSON-ready dict of the means and standard deviations; ``Normaliser(**d)`` is the inverse."""
        return asdict(self)

    def state(self, d: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """LSTM input ``(..., 2)`` from distance to the stop line (m) and speed (m/s)."""
        return torch.stack([(d - self.d_mean) / self.d_std, (v - self.v_mean) / self.v_std], dim=-1)

    def context(
        self,
        variant: str,
        d: torch.Tensor,
        v: torch.Tensor,
        fv_present: torch.Tensor,
        fv_range: torch.Tensor,
        fv_range_rate: torch.Tensor,
        tl_phase: torch.Tensor,
        tl_elapsed: torch.Tensor,
        tod: torch.Tensor,
    ) -> torch.Tensor:
        """Context features ``(..., context_size(variant))`` of a vehicle at distance ``d`` (m) to its
        stop line at speed ``v`` (m/s); inputs broadcast to one shape (phase as int codes, NaN
        range/elapsed where absent or without data). The dynamic blocks (FV, SL) come first."""
        d, v, fv_present, fv_range, fv_range_rate, tl_phase, tl_elapsed, tod = torch.broadcast_tensors(
            d, v, fv_present, fv_range, fv_range_rate, tl_phase, tl_elapsed, tod
        )
        static = self.behind_line(variant, self.context_static(variant, tl_phase, tl_elapsed, tod), d)
        return torch.cat([self.context_dynamic(variant, d, v, fv_present, fv_range, fv_range_rate), static], dim=-1)

    def context_dynamic(
        self,
        variant: str,
        d: torch.Tensor,
        v: torch.Tensor,
        fv_present: torch.Tensor,
        fv_range: torch.Tensor,
        fv_range_rate: torch.Tensor,
    ) -> torch.Tensor:
        """The blocks that change with the vehicles' states, ``(..., dynamic_size(variant))``: FV (where
        the variant has it) and SL."""
        return torch.cat(
            [self.context_fv(variant, fv_present, fv_range, fv_range_rate), stop_line_need(d, v).unsqueeze(-1)], dim=-1
        )

    def context_fv(
        self, variant: str, fv_present: torch.Tensor, fv_range: torch.Tensor, fv_range_rate: torch.Tensor
    ) -> torch.Tensor:
        """The FV block of the context ``(..., 3)`` (``(..., 0)`` for variants without it)."""
        uses_fv = Variant.of(variant).reads_fv
        if not uses_fv:
            return fv_range.new_zeros(fv_range.shape + (0,))
        p = fv_present.to(fv_range.dtype)
        r = torch.where(fv_present, (fv_range - self.r_mean) / self.r_std, torch.zeros_like(fv_range))
        rr = torch.where(fv_present, (fv_range_rate - self.rr_mean) / self.rr_std, torch.zeros_like(fv_range_rate))
        return torch.stack([p, r, rr], dim=-1)

    def context_static(
        self, variant: str, tl_phase: torch.Tensor, tl_elapsed: torch.Tensor, tod: torch.Tensor
    ) -> torch.Tensor:
        """The TL and TOD blocks ``(..., 6 + 2)`` or ``(..., 2)`` of a vehicle still before its stop
        line: known in advance over a whole forecast (through V2I), so a rollout computes them once and
        applies :meth:`behind_line` at every step."""
        uses_tl = Variant.of(variant).reads_tl
        tl_phase, tl_elapsed, tod = torch.broadcast_tensors(tl_phase, tl_elapsed, tod)
        parts = []
        if uses_tl:
            known = tl_phase <= int(Phase.R)
            onehot = [(tl_phase == int(ph)).to(tl_elapsed.dtype) for ph in Phase.known()]
            el = torch.where(
                known,
                (torch.clamp(tl_elapsed, max=ELAPSED_CAP) - self.elapsed_mean) / self.elapsed_std,
                torch.zeros_like(tl_elapsed),
            )
            parts += onehot + [el, (~known).to(tl_elapsed.dtype), torch.zeros_like(tl_elapsed)]
        angle = 2 * np.pi * tod / 24.0
        parts += [torch.sin(angle), torch.cos(angle)]
        return torch.stack(parts, dim=-1)

    def signal_change(self, variant: str, context: torch.Tensor) -> torch.Tensor:
        """1.0 where a context of ``variant`` (``(..., C)``, as :meth:`context` makes it) shows a vehicle
        before its stop line at a yellow light, or at a red one that began less than ``RED_ONSET_S``
        ago; 0.0 elsewhere, and everywhere for variants without the TL block. ``(...)``.

        It reads only the context, so a loss weighted by it still has the conditional mean (or density)
        of the action given the policy's inputs as its minimiser (see ``TrainConfig.signal_weight``)."""
        if not Variant.of(variant).reads_tl:
            return context.new_zeros(context.shape[:-1])
        tl = context[..., dynamic_size(variant) : dynamic_size(variant) + TL_FEATURES]  # G, Y, R, elapsed, ...
        elapsed = tl[..., 3] * self.elapsed_std + self.elapsed_mean
        return tl[..., 1] + tl[..., 2] * (elapsed < RED_ONSET_S)

    @staticmethod
    def behind_static(variant: str, static: torch.Tensor) -> torch.Tensor:
        """``static`` (:meth:`context_static`, ``(..., C)``) as seen from behind the stop line: the TL
        block becomes zeros and the behind-the-line flag, the TOD block is kept."""
        if not Variant.of(variant).reads_tl:
            return static
        out = static.clone()
        out[..., : TL_FEATURES - 1] = 0.0
        out[..., TL_FEATURES - 1] = 1.0
        return out

    @classmethod
    def behind_line(cls, variant: str, static: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """``static`` with the behind-the-line encoding where ``d <= BEHIND_LINE`` (m): the vehicle has
        crossed its stop line. ``d`` broadcasts against ``static``'s leading dimensions."""
        if not Variant.of(variant).reads_tl:
            return static
        return select_behind_line(d, cls.behind_static(variant, static), static)
