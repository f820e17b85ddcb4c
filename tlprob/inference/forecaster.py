"""The forecaster: the user's entry point, a thin layer over the one generative model.

>>> from tlprob import Forecaster
>>> forecaster = Forecaster()                       # the shipped models
>>> # request = forecaster.request_from_tracks(tracks, signals)   # canonical tables, or
>>> # request = ForecastRequest.from_arrays(...)                  # arrays
>>> # result = forecaster.forecast(request, horizon=5.0, n_particles=1000, seed=0)

A :class:`ForecastRequest` holds, for B vehicles, the 2 s history of ``[d, v]`` (estimates of the
tracker), the tracker's covariance of ``[d, v]`` at t0, the front vehicle's own history, the time of
day and either the signal over the horizon or where to read it (run, signal group, t0).
:meth:`Forecaster.forecast` draws particles from :func:`trajectory_model` under a particle plate
(the MDN policy), :meth:`Forecaster.most_probable` rolls the deterministic policy out through the
same model (both evaluated by the compiled kernel of :mod:`tlprob.inference.fast` by default: the same
trajectories, faster). For drivers deciding at a yellow light, each particle's pass/stop intent is drawn from
the decision model (:mod:`tlprob.policy.decision`) at t0 and kept over the horizon: a latent of the
same model. :meth:`Forecaster.condition` weights particles by new measurements (the model's
observation sites), resamples and re-forecasts.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pyro
import torch

from tlprob.config import DEFAULT_GRID, TimeGrid
from tlprob.data.schema import Phase
from tlprob.data.signals import SignalTimeline
from tlprob.dynamics import BEHIND_LINE, OVERSHOOT, STOP_SPEED
from tlprob.errors import DataError
from tlprob.inference.calibration import Calibration
from tlprob.inference.fast import compiled_rollout, thread_pools
from tlprob.inference.forecast import Forecast, decision_meta
from tlprob.inference.model import RolloutInputs, TeacherBatch, intent_marginal, trajectory_model
from tlprob.inference.request import ForecastRequest, requests_from_tracks
from tlprob.inference.signal_future import FALLBACKS, signal_future
from tlprob.policy.decision import StopDecisionModel, deciding, request_features, yellow_remaining
from tlprob.policy.features import VARIANTS, Variant
from tlprob.policy.modelfile import load_policy
from tlprob.policy.ood import OODModel
from tlprob.policy.ood import features as ood_features
from tlprob.tracking.models import TrackerParams


class Forecaster:
    """Forecasts of human-driven vehicles near a signalized intersection.

    Args:
        models_dir: directory of model files (default: the ones shipped with tlprob).
        variant: context variant of the HV policies (All, NoFV, NoTL, NoFVTL).
        fv_variant: variant of the policies that roll the front vehicle out (the paper: NoFV).
        fallback: what to do when the signal timeline does not cover the horizon (see
            :mod:`tlprob.inference.signal_future`): ``"sample"``, ``"hold"`` or ``"error"``.
        grid: time grid (must match the models').
        tracker: measurement model used by :meth:`condition` and :meth:`request_from_tracks`.
        decision: draw the intent of drivers deciding at a yellow light from the decision model's
            P(stop) (``models_dir/decision.json``); False: no intent drawn, the policy's own per-step
            mode choice. Only the TL-aware variants (All, NoFV) can: the decision model reads the signal,
            and only their MDNs read an intent.

        threads: torch, BLAS and OpenMP threads a forecast runs on (restored after it); None: the
            process's settings. The compiled kernel splits a rollout's particles over this many threads
            (:attr:`kernel_workers`). The default, 1, suits the small batches of a rollout, and keeps
            processes that forecast side by side from spinning threads on each other's cores
            (``benchmarks/bench_threads.py``); one process that forecasts alone (the live API) gains
            from all the cores.

    Where a request's time of day is unknown (NaN), forecasts assume :attr:`default_tod`, the median
    time of day of the policies' training windows (``ood.json``; :data:`DEFAULT_TOD` without it), and
    say so in ``meta["tod_assumed"]`` (per vehicle) and ``meta["tod_assumed_h"]``. A vehicle standing
    just past its stop line at red or yellow is rolled out as if it stood :data:`HELD_AT` before it
    (:func:`held_line_shift`; ``meta["held_at_line"]`` per vehicle where any is).

    Forecasts draw from torch's CPU random stream under their own seed and give the caller's stream
    back unchanged. Threads may share a forecaster: their draws take turns (a lock), so each call
    returns the particles it returns alone.
    """

    def __init__(
        self,
        models_dir: str | Path | None = None,
        variant: str = "All",
        fv_variant: str = "NoFV",
        fallback: str = "sample",
        grid: TimeGrid = DEFAULT_GRID,
        tracker: TrackerParams = TrackerParams(),
        decision: bool = True,
        threads: int | None = 1,
    ):
        if variant not in VARIANTS or fv_variant not in VARIANTS:
            raise ValueError(
                f"The 'variant' and 'fv_variant' parameters of Forecaster must be in {VARIANTS}. "
                f"Got {variant!r}, {fv_variant!r} instead."
            )
        if fallback not in FALLBACKS:
            raise ValueError(
                f"The 'fallback' parameter of Forecaster must be one of {FALLBACKS}. Got {fallback!r} instead."
            )
        self.models_dir, self.variant, self.fv_variant = models_dir, variant, fv_variant
        if threads is not None and not (isinstance(threads, int) and threads >= 1):
            raise ValueError(
                f"The 'threads' parameter of Forecaster must be an int >= 1 or None. Got {threads!r} instead."
            )
        self.fallback, self.grid, self.tracker, self.threads = fallback, grid, tracker, threads
        self._nets: dict[str, torch.nn.Module] = {}
        self._packed: dict = {}
        self._decision = StopDecisionModel.load(self._models_dir()) if decision and Variant(variant).reads_tl else None
        self._ood = OODModel.load(self._models_dir())
        self._calibration = Calibration.load(self._models_dir(), variant)
        median_tod = np.nan if self._ood is None else self._ood.median("tod")
        self.default_tod = median_tod if np.isfinite(median_tod) else DEFAULT_TOD
        if self._calibration is not None and (
            self._calibration.fv_variant != fv_variant or abs(self._calibration.dt - grid.dt) > 1e-9
        ):
            self._calibration = None  # fitted for another front-vehicle policy or grid: it does not apply

    @property
    def kernel_workers(self) -> int:
        """Threads the compiled kernel splits a rollout's particles over: :attr:`threads` (1 where None)."""
        return self.threads or 1

    @property
    def kernel_threads(self) -> int | None:
        """torch and BLAS threads around the compiled kernel's calls: one, as its :attr:`kernel_workers` take
        the cores (torch's idle OpenMP threads would spin on them); None (the process's) where
        :attr:`threads` is None."""
        return None if self.threads is None else 1

    @property
    def calibration(self) -> Calibration | None:
        """The calibration :meth:`forecast` applies by default (``calibration_<variant>.json`` of the models,
        fitted for this ``fv_variant`` and grid), or None."""
        return self._calibration

    def _models_dir(self) -> Path:
        from tlprob.policy import default_models_dir

        return Path(self.models_dir or default_models_dir())

    # ------------------------------------------------------------------ models
    def _net(self, head: str, variant: str):
        key = f"{head}_{variant}"
        if key not in self._nets:
            net, meta = load_policy(self._models_dir() / key)
            if abs(meta["dt"] - self.grid.dt) > 1e-9:
                raise DataError(
                    "bad_model_file",
                    f"model step {meta['dt']} s does not match the grid's {self.grid.dt} s",
                    source=key,
                )
            for p in net.parameters():
                p.requires_grad_(False)
            self._nets[key] = net
        return self._nets[key]

    # ------------------------------------------------------------------ inputs
    def _inputs(
        self,
        request: ForecastRequest,
        signals: SignalTimeline | None,
        steps: int,
        particles: int | None,
        rng: np.random.Generator,
    ) -> tuple[RolloutInputs, np.ndarray, np.ndarray]:
        if request.tl_phase is not None and request.tl_phase.shape[-1] >= steps:
            phase, elapsed = request.tl_phase[..., :steps], request.tl_elapsed[..., :steps]
            status = np.full(request.batch, "given", dtype=object)
        elif signals is not None and request.t0 is not None:
            future = signal_future(
                signals,
                request.run_id if request.run_id is not None else np.zeros(request.batch),
                request.signal_group if request.signal_group is not None else np.full(request.batch, "main"),
                request.t0,
                steps,
                self.grid.dt,
                self.fallback,
                particles,
                rng,
            )
            phase, elapsed, status = future.phase, future.elapsed, future.status
        else:
            raise DataError(
                "signal_coverage",
                "the request gives no signal over the horizon: pass tl_phase/tl_elapsed "
                "or a signal timeline with run_id, signal_group and t0",
                source="forecast request",
            )
        t = lambda x, dtype=torch.float32: torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)
        shift = held_line_shift(request, phase)[:, None]
        inputs = RolloutInputs(
            d_hist=t(request.d_hist + shift),
            v_hist=t(request.v_hist),
            tl_phase=t(phase, torch.long),
            tl_elapsed=t(np.nan_to_num(elapsed)),
            tod=t(np.where(np.isfinite(request.tod), request.tod, self.default_tod)),
            fv_present=t(request.fv_present, torch.bool),
            fv_d_hist=t(request.fv_d_hist + shift),
            fv_v_hist=t(request.fv_v_hist),
            x0_cov=None if request.x0_cov is None else t(request.x0_cov),
            fv_length=None if request.fv_length is None else t(request.fv_length),
        )
        return inputs, phase, status

    # ------------------------------------------------------------------ forecasts
    def forecast(
        self,
        request: ForecastRequest,
        signals: SignalTimeline | None = None,
        horizon: float = 5.0,
        n_particles: int = 1000,
        seed: int | np.random.Generator | torch.Generator = 0,
        compiled: bool | None = None,
        calibrated: bool | None = None,
    ) -> Forecast:
        """Particles from the probabilistic (MDN) model: ``n_particles`` per vehicle over ``horizon`` s.

        Calibrated by default: where the models have a :attr:`calibration`, it is applied (see
        :class:`~tlprob.inference.calibration.Calibration`: ``d`` and ``v`` rescaled per step, speeds
        kept within the rollout's bound, interval margins, Platt-scaled P(stop)) and
        ``meta["calibrated"]`` is True, with what it was fitted on in ``meta["calibration"]``.
        ``calibrated=False`` gives the rollout's raw particles; ``True`` raises
        :class:`~tlprob.errors.DataError` (``bad_model_file``) where there is no calibration to apply.

        Same ``seed``, same particles; a numpy or torch ``Generator`` as ``seed`` draws the seed from it (calls
        sharing one draw apart; ``meta["seed"]`` says which was used). Where a driver is deciding at a yellow light
        (:func:`tlprob.policy.decision.deciding`) and the policy reads an intent, each particle draws its
        pass/stop intent once, at t0, from the decision model's P(stop) (Platt-scaled where calibrated), and
        keeps it over the horizon (:func:`~tlprob.inference.model.draw_intent`); the forecast's
        :attr:`~tlprob.inference.forecast.Forecast.intent` holds the draws and ``meta["decision"]`` says
        where it applied, with the prior and the share of stop intents. ``compiled`` evaluates the model
        with the kernel of :mod:`tlprob.inference.fast` (the same particles for the same seed, tested; about
        2x faster), ``False`` runs the Pyro model itself; by default the kernel, unless the FV policy reads
        a front vehicle of its own (which the kernel does not roll out).
        """
        seed = _check_count(n_particles, seed)
        if calibrated and self._calibration is None:
            raise DataError(
                "bad_model_file",
                f"no calibration of {self.variant} for front-vehicle policy {self.fv_variant} and step "
                f"{self.grid.dt} s among the models (fit one with `tlprob calibrate`)",
                source=str(self._models_dir()),
            )
        calibration = self._calibration if calibrated is not False else None
        return self._run(
            request,
            signals,
            horizon,
            "mdn",
            int(n_particles),
            seed,
            compiled=self._compiled(compiled),
            calibration=calibration,
        )

    def most_probable(
        self,
        request: ForecastRequest,
        signals: SignalTimeline | None = None,
        horizon: float = 5.0,
        compiled: bool | None = None,
    ) -> Forecast:
        """The most probable trajectory of the deterministic policy f_d (the paper's forecast);
        ``compiled`` as for :meth:`forecast`."""
        return self._run(request, signals, horizon, "det", None, 0, compiled=self._compiled(compiled))

    def _compiled(self, compiled: bool | None) -> bool:
        return not Variant(self.fv_variant).reads_fv if compiled is None else compiled

    def _run(
        self,
        request,
        signals,
        horizon,
        head,
        particles,
        seed,
        compiled: bool = False,
        calibration: Calibration | None = None,
    ):
        """The forecast of ``request``: its inputs, the rollout, its OOD score, and the calibration applied."""
        steps = self.grid.steps_for(horizon)
        inputs, phase, status = self._inputs(request, signals, steps, particles, np.random.default_rng(seed))
        result = self._rollout(
            request, signals, inputs, phase, status, horizon, head, particles, seed, compiled, calibration
        )
        result = replace(result, ood_score=self._ood_score(request, inputs))
        result.meta["calibrated"] = calibration is not None
        if (held := held_line_shift(request, phase) != 0).any():
            result.meta["held_at_line"] = held.tolist()
        if not np.isfinite(request.tod).all():
            result.meta |= {"tod_assumed": (~np.isfinite(request.tod)).tolist(), "tod_assumed_h": self.default_tod}
        if calibration is None:
            return result
        d, v = calibration.apply(result.d, result.v)
        bound = np.maximum(request.v_hist[:, -1], self._net(head, self.variant).normaliser.v_max)
        v = np.minimum(v, bound[:, None, None]).astype(v.dtype)  # the rollout's own speed bound
        result.meta["calibration"] = calibration.summary()
        return replace(result, d=d, v=v, margins=calibration.margins(steps), rollout_outcomes=result.outcomes())

    def _rollout(self, request, signals, inputs, phase, status, horizon, head, particles, seed, compiled, calibration):
        """The rollout of ``inputs`` (the request's, from :meth:`_inputs`) as a :class:`Forecast`."""
        steps = self.grid.steps_for(horizon)
        hv, fv = self._net(head, self.variant), self._net(head, self.fv_variant)
        if head == "det":
            inputs = replace(inputs, x0_cov=None)
        elif inputs.p_stop is None and hv.config.intent:
            inputs = replace(inputs, p_stop=self._prior(request, signals, phase, status, inputs, calibration))
        threads = self.kernel_threads if compiled else self.threads
        with _seeded(seed), _threads(threads), torch.inference_mode(), pyro.validation_enabled(False):
            if compiled:
                out = compiled_rollout(
                    hv, inputs, steps, self.grid.dt, fv, particles, self._packed, self.kernel_workers
                )
            else:
                out = trajectory_model(hv, inputs, steps, self.grid.dt, fv=fv, particles=particles)
        to_np = lambda x: (x.unsqueeze(0) if particles is None else x).movedim(0, 1).numpy()  # (B, P, F)
        phase_out = np.moveaxis(phase, 0, 1) if phase.ndim == 3 else phase
        has_fv = "fv_d" in out
        fv_mask = request.fv_present[:, None, None]
        shift = held_line_shift(request, phase)[:, None, None].astype(np.float32)  # back to the real line
        result = Forecast(
            times=self.grid.dt * np.arange(1, steps + 1),
            d=to_np(out["d"]) - shift,
            v=to_np(out["v"]),
            a=to_np(out["a"]),
            d0=request.d_hist[:, -1].copy(),
            v0=request.v_hist[:, -1].copy(),
            tl_phase=phase_out,
            signal_status=status,
            fv_d=np.where(fv_mask, to_np(out["fv_d"]) - shift, np.nan) if has_fv else None,
            fv_v=np.where(fv_mask, to_np(out["fv_v"]), np.nan) if has_fv else None,
            vehicle=request.trip_id,
            t0=request.t0,
            intent=to_np(out["intent"]).astype(np.int8) if "intent" in out else None,
            meta={
                "model": f"{head}_{self.variant}",
                "fv_model": f"{head}_{self.fv_variant}",
                "seed": seed,
                "particles": particles or 1,
                "deterministic": head == "det",
                "horizon_s": horizon,
            },
        )
        if "intent" in out:
            p_stop = inputs.p_stop.numpy()
            result.meta["decision"] = decision_meta(np.isfinite(p_stop), p_stop, result.intent)
        return result

    def ood_score(self, request: ForecastRequest, signals: SignalTimeline | None = None) -> np.ndarray | None:
        """The out-of-distribution score (B,) that a forecast of ``request`` carries (:mod:`tlprob.policy.ood`),
        without forecasting; None where the models have no OOD quantiles. ``signals`` as for :meth:`forecast`."""
        inputs, _, _ = self._inputs(request, signals, 1, None, np.random.default_rng(0))
        return self._ood_score(request, inputs)

    def _ood_score(self, request: ForecastRequest, inputs: RolloutInputs) -> np.ndarray | None:
        """:mod:`tlprob.policy.ood`'s score (B,) of the request's inputs at t0; None without OOD quantiles."""
        if self._ood is None:
            return None
        at_t0 = lambda x: (x[..., 0] if x.dim() == 2 else x[0, :, 0]).numpy()
        x = ood_features(
            request.d_hist,
            request.v_hist,
            request.fv_present,
            request.fv_d_hist,
            request.fv_v_hist,
            at_t0(inputs.tl_phase),
            at_t0(inputs.tl_elapsed),
            request.tod,
        )
        return self._ood.score(x)

    def _prior(
        self,
        request: ForecastRequest,
        signals: SignalTimeline | None,
        phase: np.ndarray,
        status: np.ndarray,
        inputs: RolloutInputs,
        calibration: Calibration | None,
    ) -> torch.Tensor | None:
        """The intent prior of :meth:`intent_prior` for ``request`` at its t0, as a tensor, given the signal
        ``phase``/``status`` a forecast read (:meth:`_inputs`). The prior reads the yellow's end from as far
        ahead as the signal is known, whatever the horizon: the request's whole signal where it gave one,
        60 s of the timeline where V2I covers the forecast's (held beyond the timeline, as the filter reads
        it); sampled futures (no V2I) are the forecast's own."""
        from tlprob.inference.smc import SIGNAL_SPAN_S

        span = phase.shape[-1]
        if phase.ndim == 2 and (status == "given").all() and request.tl_phase is not None:
            span = max(span, request.tl_phase.shape[-1])
        elif phase.ndim == 2 and (status == "v2i").all():
            span = max(span, self.grid.steps_for(SIGNAL_SPAN_S))
        if span > phase.shape[-1]:
            inputs, phase, _ = self._inputs(request, signals, span, None, np.random.default_rng(0))
        p_stop = self.intent_prior(request.d_hist, request.v_hist, phase, inputs.tl_elapsed.numpy(), calibration)
        return None if p_stop is None else torch.as_tensor(p_stop, dtype=torch.float32)

    def intent_prior(
        self,
        d_hist: np.ndarray,
        v_hist: np.ndarray,
        phase: np.ndarray,
        elapsed: np.ndarray,
        calibration: Calibration | None = None,
    ) -> np.ndarray | None:
        """The decision model's P(stop) (B,) of the drivers deciding at a yellow light now
        (:func:`tlprob.policy.decision.deciding`), Platt-scaled by ``calibration``, NaN for the others; None
        where the forecaster has no decision model or no driver decides.

        Args:
            d_hist, v_hist: (B, H) histories on the grid, the last sample now.
            phase, elapsed: (B, F) or (P, B, F) the signal from now on (a yellow's end read from it; sampled
                futures averaged over).
        """
        if self._decision is None:
            return None
        phase0 = phase[..., 0] if phase.ndim == 2 else phase[0, :, 0]
        mask = deciding(phase0 == int(Phase.Y), d_hist[:, -1], v_hist[:, -1])
        if not mask.any():
            return None
        remaining = yellow_remaining(phase, elapsed, self.grid.dt)  # (B,), or (P, B) with sampled futures
        elapsed0 = elapsed[..., 0] if elapsed.ndim == 2 else elapsed[0, :, 0]
        P = 1 if remaining.ndim == 1 else len(remaining)  # switch times sampled: averaged over the futures
        tile = lambda x: np.tile(x, (P,) + (1,) * (x.ndim - 1))
        X = request_features(tile(d_hist), tile(v_hist), self.grid.dt, tile(elapsed0), remaining.reshape(-1))
        p_stop = np.where(mask, self._decision.predict(X).reshape(P, -1).mean(0), np.nan)
        if calibration is not None:
            p_stop = calibration.p_stop(p_stop)  # NaN (not deciding) stays NaN
        return p_stop

    def intent_posterior(
        self,
        request: ForecastRequest,
        v: np.ndarray,
        fv: np.ndarray | None = None,
        signals: SignalTimeline | None = None,
        calibrated: bool = True,
    ) -> np.ndarray | None:
        """P(stop) of each driver deciding at a yellow light at t0 given how it drove since: the intent
        enumerated exactly (:func:`~tlprob.inference.model.intent_marginal`) under the forecast's own prior
        (:meth:`intent_prior`, Platt-scaled where ``calibrated`` and the models have a calibration), the
        trajectory after t0 taken as exact (no measurement noise: for measurements, the
        :class:`~tlprob.inference.smc.ParticleFilter`). For recorded tracks: when did the intent show?

        Args:
            v: (B, K) the HV's speed at t0 + k·dt, k = 1..K, m/s; its actions are read off it
                (a_k = (v_{k+1} - v_k)/dt, from the request's last speed) and its positions follow.
            fv: (B, K, 2) its front vehicle's ``[d, v]`` (m to the HV's line, m/s) at the same times, NaN
                where it has none; needed where the request has a front vehicle (None: none at any step).
            signals: as for :meth:`forecast` (the prior reads as far ahead as it is known, as a forecast's).

        Returns:
            (B, K + 1) P(stop) at t0 (the prior) and after each step, NaN for the drivers not deciding at
            t0; None where the policy reads no intent or no driver decides.

        Raises:
            ValueError: ``v`` or ``fv`` of the wrong shape, or no ``fv`` for a request with a front vehicle.
        """
        v = np.asarray(v, float)
        B = request.batch
        if v.ndim != 2 or v.shape[0] != B or v.shape[1] < 1:
            raise ValueError(f"v must be (B, K) = ({B}, >= 1) speeds after t0; got {v.shape}")
        K = v.shape[1]
        if fv is None and request.fv_present.any():
            raise ValueError("the request has a front vehicle: give its states after t0 as fv (B, K, 2)")
        fv = np.full((B, K, 2), np.nan) if fv is None else np.asarray(fv, float)
        if fv.shape != (B, K, 2):
            raise ValueError(f"fv must be (B, K, 2) = ({B}, {K}, 2); got {fv.shape}")
        net = self._net("mdn", self.variant)
        inputs, phase, status = self._inputs(request, signals, K, None, np.random.default_rng(0))
        prior = self._prior(request, signals, phase, status, inputs, self._calibration if calibrated else None)
        if not net.config.intent or prior is None:
            return None
        t = lambda x: torch.as_tensor(x, dtype=torch.float32)
        speeds = np.concatenate([request.v_hist[:, -1:], v], 1)
        present = np.isfinite(fv).all(-1)
        shift = held_line_shift(request, phase)[:, None]
        batch = TeacherBatch(
            inputs.d_hist,
            inputs.v_hist,
            t(np.diff(speeds, axis=1) / self.grid.dt),
            torch.as_tensor(present),
            t(np.where(present, fv[..., 0] + shift, 0.0)),
            t(np.where(present, fv[..., 1], 0.0)),
            inputs.tl_phase,
            inputs.tl_elapsed,
            inputs.tod,
            torch.zeros(B),
        )
        with torch.inference_mode():
            _, posterior, _ = intent_marginal(net, batch, self.grid.dt, prior)
        return np.concatenate([prior.numpy()[:, None], posterior.numpy()], 1)

    # ------------------------------------------------------------------ conditioning
    def condition(
        self,
        request: ForecastRequest,
        observations: np.ndarray,
        signals: SignalTimeline | None = None,
        horizon: float = 5.0,
        n_particles: int = 1000,
        seed: int | np.random.Generator | torch.Generator = 0,
    ) -> tuple[Forecast, np.ndarray]:
        """Forecast again given noisy measurements of ``[d, v]`` made after t0.

        The streaming particle filter (:class:`~tlprob.inference.smc.ParticleFilter`) run over the
        measured steps: each step proposes the particles' actions from the model given the measurement,
        weights them by it under the tracker's measurement model and resamples where the weights have
        degenerated; the intents of deciding drivers are weighted alike. After the last measurement the
        futures are drawn from the model, from the filtered particles; the steps up to it are the
        particles' filtered paths.

        Args:
            observations: (B, F, 2) measured ``[d, v]`` at t0 + (k+1)·dt, NaN where not measured.

        The posterior is not calibrated (``meta["calibrated"]`` False): a :attr:`calibration` is fitted on
        forecasts from t0 alone.

        Returns:
            ``(forecast, ess)``: the conditioned forecast and, per vehicle (B,), the smallest effective
            sample size of the weights over the measured steps (``n_particles`` when nothing is measured).

        Raises:
            FilterCollapse: (:class:`tlprob.inference.smc.FilterCollapse`) a measurement implausible under
                every particle.
        """
        from tlprob.inference.smc import ParticleFilter

        steps = self.grid.steps_for(horizon)
        seed = _check_count(n_particles, seed)
        obs = np.asarray(observations, float)
        if obs.shape != (request.batch, steps, 2):
            raise ValueError(f"observations must be (B, F, 2) = ({request.batch}, {steps}, 2); got {obs.shape}")
        seen = np.flatnonzero(np.isfinite(obs).any(-1).any(0))  # steps with any measured component
        last = int(seen.max() + 1) if seen.size else 0
        filt = ParticleFilter(self, n_particles, seed, keep_paths=True)
        filt.init(request, signals)
        ess = np.full(request.batch, float(n_particles))
        for k in range(last):
            step_ess = filt.step(obs[:, k])
            if k in seen:
                ess = np.minimum(ess, step_ess)
        posterior = filt.forecast(horizon, since_t0=True)
        posterior.meta |= {"conditioned_on_steps": last, "ess": ess.tolist()}
        return posterior, ess

    # ------------------------------------------------------------------ tables
    def request_from_tracks(
        self, tracks: pd.DataFrame, signals: SignalTimeline | None = None, t0: float | None = None, trip_id=None
    ) -> ForecastRequest:
        """A request for each trip of a canonical tracks table (or only ``trip_id``), at time ``t0``
        (default: each trip's last sample).

        The trip's measurements up to t0 are filtered and smoothed by the tracker (only the past: what
        is known at t0; see :mod:`tlprob.inference.request`); the history is read on the model grid and
        the covariance of ``[d, v]`` at t0 is the filter's. ``signals`` is not read here: pass it to
        :meth:`forecast`.
        """
        tr = tracks if trip_id is None else tracks[tracks["trip_id"] == trip_id]
        if t0 is not None:
            tr = tr[tr["time"] <= t0 + 1e-9]
        if tr.empty:
            raise DataError(
                "too_short", "no measurements up to t0" if t0 is not None else f"no trip {trip_id}", source="tracks"
            )
        last = tr.groupby("trip_id", sort=True)["time"].max()
        origins = last.to_numpy() if t0 is None else np.full(len(last), float(t0))
        return requests_from_tracks(tr, last.index.to_numpy(), origins, self.grid, self.tracker)


#: Where a vehicle standing just past its stop line at red or yellow is put for the rollout, m before the
#: line: where the training corpus's queue leaders stand.
HELD_AT = 1.0


def held_line_shift(request: ForecastRequest, phase: np.ndarray) -> np.ndarray:
    """(B,) m: for a vehicle at rest at t0 (below :data:`~tlprob.dynamics.STOP_SPEED`) less than
    :data:`~tlprob.dynamics.OVERSHOOT` past its stop line (``d <= 0``) while the signal over the first
    step is red or yellow, the shift that puts it ``HELD_AT`` before the line; 0 for every other
    vehicle. Real drivers stop a little past the line at red and wait there; to the policies a vehicle
    past the line has the signal behind it, so the rollout moves it (its history and its front vehicle
    alike) to where they would hold it, and the forecast moves it back. ``phase``: (B, F) or (P, B, F)
    codes."""
    d0, v0 = request.d_hist[:, -1], request.v_hist[:, -1]
    first = phase[..., 0] if phase.ndim == 2 else phase[0, :, 0]
    held = (d0 <= BEHIND_LINE) & (d0 > -OVERSHOOT) & (v0 < STOP_SPEED) & np.isin(first, [Phase.R, Phase.Y])
    return np.where(held, HELD_AT - d0, 0.0)


#: The time of day (h) assumed where a request's is unknown and the models have no training median (``ood.json``).
DEFAULT_TOD = 12.0

#: Most particles per vehicle a forecast draws (memory: about 1.2 kB per particle and 5 s of horizon).
MAX_PARTICLES = 100_000

#: Held while a forecast draws from torch's random stream, so that threads sharing it stay reproducible.
_RNG_LOCK = threading.Lock()


@contextmanager
def _seeded(seed: int):
    """Draw from torch's CPU stream seeded with ``seed``, and give the caller's stream back untouched after."""
    with _RNG_LOCK, torch.random.fork_rng(devices=[]):
        torch.default_generator.manual_seed(seed)  # the CPU stream only: torch.manual_seed also seeds lazy GPU state
        yield


@contextmanager
def _threads(n: int | None):
    """Run torch, BLAS and OpenMP on ``n`` threads (None: as they are), and restore them after."""
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        with thread_pools().limit(limits=n):
            yield
    finally:
        torch.set_num_threads(before)


def _check_count(n_particles, seed) -> int:
    """The seed of a forecast: ``seed`` itself where it is an int in [0, 2**63), or one drawn from it where it
    is a numpy or torch ``Generator`` (so that calls sharing one Generator draw apart, reproducibly from its
    state). Raise ValueError unless ``n_particles`` is an int in [1, MAX_PARTICLES] and ``seed`` one of these."""
    is_int = lambda x: isinstance(x, (int, np.integer)) and not isinstance(x, bool)
    if not (is_int(n_particles) and 1 <= n_particles <= MAX_PARTICLES):
        raise ValueError(
            f"The 'n_particles' parameter must be an int in [1, {MAX_PARTICLES}]. Got {n_particles!r} instead."
        )
    if isinstance(seed, np.random.Generator):
        return int(seed.integers(2**63))
    if isinstance(seed, torch.Generator):
        return int(torch.randint(2**62, (1,), generator=seed))
    if not (is_int(seed) and 0 <= seed < 2**63):
        raise ValueError(
            f"The 'seed' parameter must be an int in [0, 2**63) or a numpy or torch Generator. Got {seed!r} instead."
        )
    return int(seed)
