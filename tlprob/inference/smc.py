"""A streaming particle filter over the one generative model: P(stop | everything measured so far), every tick.

:class:`ParticleFilter` follows Pyro's ``SMCFilter`` protocol: :meth:`~ParticleFilter.init` from a
:class:`~tlprob.inference.request.ForecastRequest`, :meth:`~ParticleFilter.step` with each new
measurement, :meth:`~ParticleFilter.forecast` and :meth:`~ParticleFilter.p_stop` at any time. Each
particle carries the state of :func:`~tlprob.inference.model.trajectory_model` at the current step: the
HV's ``[d, v]`` and LSTM state, its pass/stop intent, and its front vehicle's ``[d, v]`` and LSTM state.
A step is one step of the compiled kernel of :mod:`tlprob.inference.fast`, with each particle's action
drawn from the model's mixture given the new measurement (the fully adapted proposal: the action is
Gaussian per component and the measured ``[d, v]`` linear in it, by eq. 6-7) and weighted by the
measurement's predictive density under the tracker's measurement model (the model's observation site);
the weights are resampled where they have degenerated. A step costs O(particles), whatever came
before: nothing is re-traced from t0.

A driver who is deciding at a yellow light, at t0 or at any later step, draws each particle's intent once,
from the decision model's P(stop) at that step (Platt-scaled where the forecaster is calibrated); the
measurements after it weigh the intents, and :meth:`~ParticleFilter.p_stop` is the weighted share of
particles that intend to stop.

The filter reads the signal from the request's ``tl_phase``/``tl_elapsed``, or from a
:class:`~tlprob.data.signals.SignalTimeline` (its ``run_id``, ``signal_group`` and ``t0``), or from
what each :meth:`~ParticleFilter.step` is given (a SPaT message); where none covers the time, the
current phase is held (``signal_status`` says ``held``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from tlprob.data.signals import SignalTimeline
from tlprob.errors import DataError
from tlprob.inference.fast import KernelState, stack_noise, stack_shares
from tlprob.inference.forecast import Forecast, decision_meta
from tlprob.inference.request import ForecastRequest
from tlprob.inference.signal_future import signal_future
from tlprob.policy.decision import REMAINING_CAP
from tlprob.policy.networks import INTENT_GO, INTENT_STOP

#: Seconds of signal read from a timeline at a time (re-read when the filter or a forecast goes past it).
SIGNAL_SPAN_S = 60.0


class FilterCollapse(RuntimeError):
    """The effective sample size of a vehicle's weights fell below the filter's ``min_ess`` at a step:
    the measurement is implausible under every particle (a wrong track, a jump, a model far from this
    driver). Re-initialise that vehicle from its latest history (:meth:`ParticleFilter.init`).

    Attributes:
        vehicles: (n,) indices of the vehicles whose weights collapsed.
        step: the step (1 = the first after t0) of the measurement.
        ess: (n,) their effective sample sizes.
    """

    def __init__(self, vehicles: np.ndarray, step: int, ess: np.ndarray):
        self.vehicles, self.step, self.ess = vehicles, step, ess
        super().__init__(
            f"the particle filter collapsed at step {step}: effective sample size {np.round(ess, 2).tolist()} "
            f"of vehicle(s) {vehicles.tolist()}; the measurement is implausible under every particle "
            "(re-initialise those vehicles)"
        )


class ParticleFilter:
    """Sequential importance resampling on :func:`~tlprob.inference.model.trajectory_model`, step by step.

    Args:
        forecaster: whose policies, decision model, grid and tracker (measurement sigmas) to use.
        n_particles: particles per vehicle.
        seed: seeds the filter's own random stream (a numpy ``Generator``; torch's is read once, at
            :meth:`init`, under this seed, as a forecast would, and given back untouched); a numpy or
            torch ``Generator`` gives the seed instead (as for :meth:`Forecaster.forecast`).
        resample_below: resample a vehicle's particles (systematically) when its effective sample size
            falls below this share of ``n_particles``.
        min_ess: a vehicle whose effective sample size falls below this has collapsed: ``on_collapse``
            ``"raise"`` raises :class:`FilterCollapse`; ``"mark"`` marks it in :attr:`collapsed` and goes
            on (its particles resampled), for batches where one implausible track must not stop the rest.
        roughen: after resampling, jitter each particle's ``d`` and ``v`` by this share of the measurement
            sigmas (Gaussian), so that copies of one ancestor spread again.
        keep_paths: keep every step's particle states and the resampling ancestry, so that
            :meth:`forecast` can give the paths since t0 (memory grows with the steps: off for a stream).
    """

    def __init__(
        self,
        forecaster,
        n_particles: int = 1000,
        seed: int | np.random.Generator | torch.Generator = 0,
        resample_below: float = 0.5,
        min_ess: float = 1.5,
        roughen: float = 0.1,
        keep_paths: bool = False,
        on_collapse: str = "raise",
    ):
        from tlprob.inference.forecaster import _check_count

        seed = _check_count(n_particles, seed)
        if not 0 < resample_below <= 1:
            raise ValueError(f"The 'resample_below' parameter must be in (0, 1]. Got {resample_below!r} instead.")
        if not 1 <= min_ess <= n_particles:
            raise ValueError(f"The 'min_ess' parameter must be in [1, n_particles]. Got {min_ess!r} instead.")
        self.forecaster, self.n_particles, self.seed = forecaster, int(n_particles), int(seed)
        self.resample_below, self.min_ess, self.roughen = resample_below, min_ess, roughen
        self.keep_paths = keep_paths
        if on_collapse not in ("raise", "mark"):
            raise ValueError(f"The 'on_collapse' parameter must be 'raise' or 'mark'. Got {on_collapse!r} instead.")
        self.on_collapse = on_collapse
        self.sigma = np.array([forecaster.tracker.d_sigma, forecaster.tracker.v_sigma])
        self._kernel: KernelState | None = None

    # ------------------------------------------------------------------ protocol
    def init(self, request: ForecastRequest, signals: SignalTimeline | None = None) -> None:
        """Start from ``request`` at its t0: particles drawn as a forecast draws them (the tracker's state,
        the LSTM's reading of the history, the intents of drivers deciding at t0), weights equal."""
        from tlprob.inference.forecaster import _seeded, _threads

        f = self.forecaster
        self.request, self.signals, self.k = request, signals, 0
        self._rng = np.random.default_rng([self.seed, 7])
        given = None if request.tl_phase is None else request.tl_phase.shape[-1]
        inputs, phase, status = f._inputs(request, signals, given or self._signal_steps(), None, self._rng)
        self._phase, self._elapsed, self.signal_status = phase, inputs.tl_elapsed.numpy(), status
        self._phase0 = phase  # the signal from t0, for paths since t0
        self._shares = None
        self._announced: tuple | None = None  # (step, phase, elapsed) of the last SPaT message
        hv, fv = f._net("mdn", f.variant), f._net("mdn", f.fv_variant)
        if hv.config.intent:
            inputs = replace(inputs, p_stop=f._prior(request, signals, phase, status, inputs, f.calibration))
        self.inputs = inputs
        with _seeded(self.seed), _threads(f.kernel_threads):
            self._kernel, intent = KernelState.start(hv, inputs, fv, self.n_particles, f._packed)
        B, P = request.batch, self.n_particles
        self._has_intent = np.zeros(B, bool) if intent is None else torch.isfinite(inputs.p_stop).numpy()
        self.logw = np.zeros((P, B))
        self.ess = np.full(B, float(P))
        self.collapsed = np.zeros(B, bool)
        self._shift = inputs.d_hist[:, -1].numpy() - request.d_hist[:, -1]  # the held-line shift
        self._means = [inputs.d_hist.numpy().astype(float), request.v_hist.astype(float)]  # (B, H) histories
        self._paths: list[np.ndarray] = []  # with keep_paths: per step, (5, N) states after it
        self._ancestry: list[np.ndarray | None] = []  # and the flat ancestors of its resampling

    def step(
        self,
        measurement: np.ndarray,
        fv_measurement: np.ndarray | None = None,
        tl_phase: np.ndarray | None = None,
        tl_elapsed: np.ndarray | None = None,
    ) -> np.ndarray:
        """Advance one grid step and weigh the particles by ``measurement``.

        Args:
            measurement: (B, 2) measured ``[d, v]`` (m, m/s) of each HV at the new step; NaN where not
                measured (then the step only propagates).
            fv_measurement: optional (B, 2) measured ``[d, v]`` of each vehicle's front vehicle (where it
                has one), weighed alike.
            tl_phase, tl_elapsed: optional (B, F') the signal from the step just ended on (a SPaT
                message: phase codes and elapsed seconds); it replaces what the filter read before.

        Returns:
            (B,) the effective sample size of each vehicle's weights after this measurement (before any
            resampling).

        Raises:
            FilterCollapse: a vehicle's effective sample size fell below ``min_ess`` (``on_collapse="raise"``).
        """
        from tlprob.inference.forecaster import _threads

        start = self._step_start(measurement, fv_measurement, tl_phase, tl_elapsed)
        with _threads(self.forecaster.kernel_threads):
            res, loglik = self._kernel.run(
                start.shares, 1, self.forecaster.grid.dt, start.noise, start.measured, self.forecaster.kernel_workers
            )
        return self._step_finish(res, loglik)

    def _step_start(self, measurement, fv_measurement, tl_phase, tl_elapsed) -> _StepStart:
        """What :meth:`step` rolls out: the measurements checked and moved to the model's line, the signal set
        and the intents of newly deciding drivers drawn, the signal's projection and the noise of one step."""
        kernel = self._require()
        B = self.request.batch
        z = _measured(measurement, (B, 2), "measurement")
        z_fv = None if fv_measurement is None else _measured(fv_measurement, (B, 2), "fv_measurement")
        if tl_phase is not None:
            self._set_signal(np.asarray(tl_phase), np.asarray(tl_elapsed, float))
        self._draw_new_intents()
        shifted = lambda x: np.stack([x[:, 0] + self._shift, x[:, 1]], -1)[None]  # to the model's line, (1, B, 2)
        fv_z = np.full((B, 2), np.nan) if z_fv is None else np.where(self.request.fv_present[:, None], z_fv, np.nan)
        measured = (shifted(z), shifted(fv_z) if kernel.roll_fv else np.zeros((1, 0, 2)), self.sigma)
        return _StepStart(self._signal_shares(1), self._noise(1), measured)

    def _step_finish(self, res: np.ndarray, loglik: np.ndarray) -> np.ndarray:
        """The rest of :meth:`step` once the kernel has stepped this filter's particles (its output ``res``
        (5, N, 1) and their log-weights ``loglik`` (N,)): weights, ESS, collapse and resampling."""
        B, P = self.request.batch, self.n_particles
        if self.keep_paths:
            self._paths.append(res[:, :, 0].copy())
            self._ancestry.append(None)
        self.k += 1
        self._phase, self._elapsed = self._phase[:, 1:], self._elapsed[:, 1:]
        self._shares = tuple([x[1:] for x in agent] for agent in self._shares)
        loglik = loglik.reshape(P, B)
        self.logw += loglik
        w = self.weights()
        ess = 1.0 / (w**2).sum(0)
        collapsed = np.flatnonzero(ess < self.min_ess)
        if collapsed.size and self.on_collapse == "raise":
            raise FilterCollapse(collapsed, self.k, ess[collapsed])
        self.collapsed[collapsed] = True
        self.ess = ess
        self._remember(w)
        low = ess < self.resample_below * P
        if low.any():
            self._resample(np.flatnonzero(low), w)
        return ess

    def weights(self) -> np.ndarray:
        """(P, B) normalised weights of the particles."""
        w = np.exp(self.logw - self.logw.max(0, keepdims=True))
        return w / w.sum(0, keepdims=True)

    def p_stop(self) -> np.ndarray:
        """(B,) the weighted share of particles that intend to stop: P(stop | the measurements so far) of
        the drivers who have decided (at t0 or since); NaN for the others (no intent drawn yet)."""
        kernel = self._require()
        if not kernel.intent.size:
            return np.full(self.request.batch, np.nan)
        stop = kernel.intent.reshape(self.n_particles, -1) == INTENT_STOP
        return np.where(self._has_intent, (self.weights() * stop).sum(0), np.nan)

    def forecast(self, horizon: float = 5.0, since_t0: bool = False) -> Forecast:
        """Particles of every vehicle over ``horizon`` seconds from the current step: the filter's
        particles resampled to equal weights (systematically), then rolled out by the kernel (a copy: the
        filter's own state is left as it is). With ``since_t0`` (a filter that keeps its paths) the
        horizon counts from t0 instead, and the particles' filtered paths, traced back through their
        ancestry, fill the steps up to now. Not calibrated (``meta["calibrated"]`` False): a calibration
        is fitted on forecasts from a history alone."""
        from tlprob.inference.forecaster import _threads

        start = self._forecast_start(horizon, since_t0)
        with _threads(self.forecaster.kernel_threads):
            res, _ = start.state.run(
                start.shares, start.steps, self.forecaster.grid.dt, start.noise, workers=self.forecaster.kernel_workers
            )
        return self._forecast_result(start, res)

    def _forecast_start(self, horizon: float, since_t0: bool) -> _ForecastStart:
        """What :meth:`forecast` rolls out: the particles resampled to equal weights, the signal and the noise."""
        kernel = self._require()
        total = self.forecaster.grid.steps_for(horizon)
        steps = total - self.k if since_t0 else total
        if since_t0 and (not self.keep_paths or steps < 0):
            raise ValueError(
                f"a forecast since t0 needs a filter that keeps its paths and a horizon of at least its "
                f"{self.k} steps; got keep_paths={self.keep_paths}, {total} steps"
            )
        flat = _flat(systematic_resample(self.weights(), self._rng))
        future = kernel.copy()
        future.take(flat)
        return _ForecastStart(future, flat, self._signal_shares(steps), self._noise(steps), steps, horizon, since_t0)

    def _forecast_result(self, start: _ForecastStart, res: np.ndarray) -> Forecast:
        """The :class:`Forecast` of :meth:`forecast` from the kernel's output ``res`` (5, N, F) of ``start``."""
        f, steps, since_t0 = self.forecaster, start.steps, start.since_t0
        B, P = self.request.batch, self.n_particles
        if since_t0:
            res = np.concatenate([self._traced(start.flat), res], -1)
        shaped = lambda x: np.moveaxis(x.reshape(P, B, -1), 0, 1)  # (B, P, F)
        shift = self._shift[:, None, None].astype(np.float32)
        d0, v0 = (self.request.d_hist[:, -1], self.request.v_hist[:, -1]) if since_t0 else self.means()
        phase = np.concatenate([self._phase0[:, : self.k], self._phase[:, :steps]], 1) if since_t0 else None
        future = start.state
        intent = future.intent.reshape(P, B).T.astype(np.int8) if future.intent.size else None
        fv = future.roll_fv
        result = Forecast(
            times=f.grid.dt * np.arange(1, res.shape[-1] + 1),
            d=shaped(res[0]) - shift,
            v=shaped(res[1]),
            a=shaped(res[2]),
            d0=d0,
            v0=v0,
            tl_phase=self._phase[:, :steps].copy() if phase is None else phase,
            signal_status=self.signal_status,
            fv_d=np.where(self.request.fv_present[:, None, None], shaped(res[3]) - shift, np.nan) if fv else None,
            fv_v=np.where(self.request.fv_present[:, None, None], shaped(res[4]), np.nan) if fv else None,
            vehicle=self.request.trip_id,
            t0=None if self.request.t0 is None else self.request.t0 + (0 if since_t0 else self.k) * f.grid.dt,
            intent=intent,
            meta={
                "model": f"mdn_{f.variant}",
                "fv_model": f"mdn_{f.fv_variant}",
                "seed": self.seed,
                "particles": P,
                "deterministic": False,
                "horizon_s": start.horizon,
                "calibrated": False,
                "filtered_steps": self.k,
                "ess": self.ess.tolist(),
            },
        )
        if intent is not None:
            result.meta["decision"] = decision_meta(self._has_intent, self.p_stop(), intent)
        return result

    def _traced(self, flat: np.ndarray) -> np.ndarray:
        """The kept paths of particles ``flat`` (N,) of now, traced back through the resampling ancestry:
        ``d, v, a, fv_d, fv_v`` stacked, ``(5, N, k)``."""
        past = np.empty((5, flat.size, self.k), np.float32)
        idx = flat
        for j in range(self.k - 1, -1, -1):
            if self._ancestry[j] is not None:
                idx = self._ancestry[j][idx]
            past[:, :, j] = self._paths[j][:, idx]
        return past

    def means(self) -> tuple[np.ndarray, np.ndarray]:
        """(B,) the weighted means of ``d`` (m, to the real stop line) and ``v`` (m/s) now."""
        d, v = self._weighted_state(self.weights())
        return d - self._shift, v

    def _weighted_state(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B,) the means of the particles' ``d`` (to the model's line) and ``v`` under weights ``w`` (P, B)."""
        kernel, P = self._require(), self.n_particles
        return tuple((w * x.reshape(P, -1)).sum(0) for x in kernel.state[:2])

    # ------------------------------------------------------------------ internals
    def _require(self) -> KernelState:
        if self._kernel is None:
            raise RuntimeError("the filter has not been started: call init(request) first")
        return self._kernel

    def _signal_steps(self) -> int:
        return self.forecaster.grid.steps_for(SIGNAL_SPAN_S)

    def _signal_shares(self, steps: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The kernel's projected signal (:meth:`KernelState.shares`) from the current step over ``steps``,
        projected once per signal the filter holds."""
        if self._phase.shape[1] < steps and self._announced is not None:  # the last SPaT message, from now on
            k, phase, elapsed = self._announced
            if phase.shape[1] - (self.k - k) > self._phase.shape[1]:
                self._phase, self._elapsed, self._shares = phase[:, self.k - k :], elapsed[:, self.k - k :], None
        if self._phase.shape[1] < steps:
            self._extend_signal(steps)
        if self._shares is None:
            self._shares = self._kernel.shares(self._signal_inputs(), self._phase.shape[1])
        return tuple([x[:steps] for x in agent] for agent in self._shares)

    def _signal_inputs(self, phase: np.ndarray | None = None, elapsed: np.ndarray | None = None):
        """The rollout inputs with the signal ``phase``/``elapsed`` (default: the one the filter holds, from
        the current step on)."""
        phase, elapsed = (self._phase, self._elapsed) if phase is None else (phase, elapsed)
        t = lambda x, dtype=torch.float32: torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)
        return replace(self.inputs, tl_phase=t(phase, torch.long), tl_elapsed=t(np.nan_to_num(elapsed)))

    def _extend_signal(self, steps: int) -> None:
        request, dt = self.request, self.forecaster.grid.dt
        span = max(steps, self._signal_steps())
        if self.signals is not None and request.t0 is not None:
            future = signal_future(
                self.signals,
                request.run_id if request.run_id is not None else np.zeros(request.batch),
                request.signal_group if request.signal_group is not None else np.full(request.batch, "main"),
                request.t0 + self.k * dt,
                span,
                dt,
                "hold",
            )
            self._set_signal(future.phase, future.elapsed, future.status)
            return
        if self._phase.shape[1] == 0:
            raise DataError(
                "signal_coverage",
                f"the filter has no signal at step {self.k}: give a SPaT message to step(), or a timeline to init()",
                source="particle filter",
            )
        n = span - self._phase.shape[1]
        last_phase, last_elapsed = self._phase[:, -1:], self._elapsed[:, -1:]
        self._phase = np.concatenate([self._phase, np.repeat(last_phase, n, 1)], 1)
        self._elapsed = np.concatenate([self._elapsed, last_elapsed + dt * np.arange(1, n + 1)], 1)
        self._shares = None
        self.signal_status = np.full(request.batch, "held", dtype=object)

    def _set_signal(self, phase: np.ndarray, elapsed: np.ndarray, status: np.ndarray | None = None) -> None:
        """Hold the signal ``phase``/``elapsed`` (B, F') from the current step on. Where the one held already
        starts as it does and covers at least half of it (a SPaT message that repeats what was announced),
        the held one and its projection stay, and the message is kept for a forecast that reaches past the
        held one: a filter stepped with every message projects its signal once per half span."""
        B = self.request.batch
        if phase.ndim != 2 or phase.shape[0] != B or elapsed.shape != phase.shape or phase.shape[1] < 1:
            raise ValueError(f"tl_phase and tl_elapsed must both be (B, F') = ({B}, >= 1); got {phase.shape}")
        phase, elapsed = phase.astype(np.int64), elapsed.astype(float)
        self.signal_status = np.full(B, "given", dtype=object) if status is None else status
        self._announced = (self.k, phase, elapsed)
        held = self._phase.shape[1]
        if (
            self._shares is not None
            and held <= phase.shape[1] <= 2 * held
            and np.array_equal(phase[:, :held], self._phase)
            and np.allclose(elapsed[:, :held], self._elapsed, rtol=0, atol=1e-6, equal_nan=True)
        ):
            return
        self._phase, self._elapsed, self._shares = phase, elapsed, None

    def _noise(self, steps: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """The random numbers of ``steps`` steps of every agent's mixture draws, from the filter's stream, in
        the kernel's form (``log(-log u)`` (F, N, K) and ``eps`` (F, N), float32)."""
        N = self.n_particles * self.request.batch
        out = []
        for net in self._kernel.agents:
            u = np.clip(self._rng.random((steps, N, net.config.components), np.float32), 1e-12, 1 - 1e-7)
            out.append((np.log(-np.log(u)), self._rng.standard_normal((steps, N), np.float32)))
        return out

    def _remember(self, w: np.ndarray) -> None:
        """Append the weighted mean state of each vehicle to the histories the decision model reads."""
        now = self._weighted_state(w)
        self._means = [np.concatenate([h[:, 1:], x[:, None]], 1) for h, x in zip(self._means, now)]

    def _draw_new_intents(self) -> None:
        """For drivers who are now deciding at a yellow light and have no intent yet, draw each particle's."""
        kernel, f = self._kernel, self.forecaster
        hv = f._net("mdn", f.variant)
        if not hv.config.intent or self._has_intent.all():
            return
        steps = f.grid.steps_for(REMAINING_CAP)
        if self._phase.shape[1] < steps:
            self._extend_signal(steps)
        phase, elapsed = self._phase[:, :steps], np.nan_to_num(self._elapsed[:, :steps])
        p_stop = f.intent_prior(self._means[0], self._means[1], phase, elapsed, f.calibration)
        if p_stop is None:
            return
        new = np.isfinite(p_stop) & ~self._has_intent
        if not new.any():
            return
        P, B = self.n_particles, self.request.batch
        intent = kernel.intent.reshape(P, B) if kernel.intent.size else np.zeros((P, B), np.float32)
        draw = self._rng.random((P, B)) < p_stop[None, :]
        intent = np.where(new[None, :], np.where(draw, INTENT_STOP, INTENT_GO), intent).astype(np.float32)
        kernel.intent = np.ascontiguousarray(intent.reshape(-1))
        self._has_intent |= new

    def _resample(self, vehicles: np.ndarray, w: np.ndarray) -> None:
        """Systematic resampling of ``vehicles``' particles, their weights made equal, ``d``/``v`` roughened."""
        P, B = self.n_particles, self.request.batch
        ancestors = np.tile(np.arange(P)[:, None], (1, B))
        ancestors[:, vehicles] = systematic_resample(w[:, vehicles], self._rng)
        flat = _flat(ancestors)
        self._kernel.take(flat)
        if self.keep_paths:
            self._ancestry[-1] = flat
        self.logw[:, vehicles] = 0.0
        if self.roughen > 0:
            d, v = (x.reshape(P, B) for x in self._kernel.state[:2])
            jitter = self._rng.standard_normal((2, P, vehicles.size)).astype(np.float32)
            d[:, vehicles] += np.float32(self.roughen * self.sigma[0]) * jitter[0]
            v[:, vehicles] = np.maximum(v[:, vehicles] + np.float32(self.roughen * self.sigma[1]) * jitter[1], 0)


@dataclass
class _StepStart:
    """A step of a filter, ready to roll out: the signal's projection and the noise of one step, and the
    measurements ``(z, z_fv, sigma)`` in the kernel's form."""

    shares: tuple
    noise: list
    measured: tuple


@dataclass
class _ForecastStart:
    """A forecast of a filter, ready to roll out: the resampled particles (``flat``: their indices), the
    signal's projection and the noise over ``steps``."""

    state: KernelState
    flat: np.ndarray
    shares: tuple
    noise: list
    steps: int
    horizon: float
    since_t0: bool


def _run_together(
    forecaster, states: list[KernelState], shares: list, noises: list, steps: int, measured: list | None = None
) -> list[tuple[np.ndarray, np.ndarray]]:
    """:meth:`KernelState.run` of each of ``states`` (of ``forecaster``'s filters, the same particles) over
    ``steps`` with its own signal projection ``shares[i]``, noise ``noises[i]`` and, where given,
    measurements ``measured[i]`` (``(z, z_fv, sigma)`` in the kernel's form): those with and those without a
    front vehicle each stacked into one pass of the kernel, each state then as its own run leaves it.
    Returns per state its output ``(5, N, F)`` and the log-weights of its particles ``(N,)``."""
    from tlprob.inference.forecaster import _threads

    results: list = [None] * len(states)
    groups: dict[bool, list[int]] = {}
    for i, state in enumerate(states):
        groups.setdefault(state.roll_fv, []).append(i)
    for members in groups.values():
        stacked = KernelState.stack([states[i] for i in members])
        joint = None
        if measured is not None:
            z, z_fv = (np.concatenate([measured[i][j] for i in members], 1) for j in range(2))
            joint = (z, z_fv, measured[members[0]][2])
        with _threads(forecaster.kernel_threads):
            res, loglik = stacked.run(
                stack_shares([shares[i] for i in members]),
                steps,
                forecaster.grid.dt,
                stack_noise([noises[i] for i in members], stacked.shape[0]),
                joint,
                forecaster.kernel_workers,
            )
        sizes = [states[i].shape[1] for i in members]
        parts = zip(stacked.unstack(sizes), stacked.split(res, sizes), stacked.split(loglik[None, :, None], sizes))
        for i, ((state, fv_state), piece, part_loglik) in zip(members, parts):
            states[i].state, states[i].fv_state = state, fv_state
            results[i] = (piece, part_loglik[0, :, 0])
    return results


def forecast_many(filters: list[ParticleFilter], horizon: float = 5.0) -> list[Forecast]:
    """:meth:`ParticleFilter.forecast` of each of ``filters`` (the same forecaster and particles), those with
    and those without a front vehicle each rolled out in one pass of the kernel: the forecasts each would
    give alone, at a fraction of the cost for many small filters."""
    starts = [f._forecast_start(horizon, False) for f in filters]
    outputs = _run_together(
        filters[0].forecaster,
        [start.state for start in starts],
        [start.shares for start in starts],
        [start.noise for start in starts],
        starts[0].steps,
    )
    return [f._forecast_result(start, res) for f, start, (res, _) in zip(filters, starts, outputs)]


def step_many(
    filters: list[ParticleFilter],
    measurements: list[np.ndarray],
    fv_measurements: list[np.ndarray | None] | None = None,
    signals: list[tuple[np.ndarray, np.ndarray] | None] | None = None,
) -> list[np.ndarray | FilterCollapse]:
    """:meth:`ParticleFilter.step` of each of ``filters`` (the same forecaster and particles) with its own
    ``measurements[i]``, ``fv_measurements[i]`` and SPaT message ``signals[i]`` (``(tl_phase, tl_elapsed)``;
    None: none), those with and those without a front vehicle each stepped in one pass of the kernel: what
    each step would give alone, without a kernel call per filter.

    Returns:
        Per filter its ESS (B,), or the :class:`FilterCollapse` its step raised (``on_collapse="raise"``; the
        filter is then as :meth:`~ParticleFilter.step` leaves it on a raise): one collapse does not stop the
        others' steps.
    """
    n = len(filters)
    fv_measurements = fv_measurements or [None] * n
    signals = signals or [None] * n
    if not len(measurements) == len(fv_measurements) == len(signals) == n:
        raise ValueError(
            f"step_many needs one measurement, FV measurement and signal per filter: {n} filters, "
            f"{len(measurements)}, {len(fv_measurements)} and {len(signals)} given"
        )
    if any(f.forecaster is not filters[0].forecaster for f in filters):
        raise ValueError("step_many steps filters of one forecaster together")
    starts = [
        f._step_start(z, z_fv, *(signal or (None, None)))
        for f, z, z_fv, signal in zip(filters, measurements, fv_measurements, signals)
    ]
    outputs = _run_together(
        filters[0].forecaster,
        [f._kernel for f in filters],
        [start.shares for start in starts],
        [start.noise for start in starts],
        1,
        [start.measured for start in starts],
    )
    results: list = []
    for f, (res, loglik) in zip(filters, outputs):
        try:
            results.append(f._step_finish(res, loglik))
        except FilterCollapse as collapse:
            results.append(collapse)
    return results


def systematic_resample(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling of weights (P, B) (columns sum to 1) -> ancestor indices (P, B)."""
    P, B = w.shape
    u = (rng.random(B) + np.arange(P)[:, None]) / P
    cdf = np.cumsum(w, 0)
    cdf[-1] = 1.0
    return np.stack([np.searchsorted(cdf[:, b], u[:, b]) for b in range(B)], 1)


def _flat(ancestors: np.ndarray) -> np.ndarray:
    """Ancestors (P, B) of each vehicle's particles as flat particle indices (N,) of the kernel's layout."""
    P, B = ancestors.shape
    return (ancestors * B + np.arange(B)).reshape(-1)


def _measured(x, shape: tuple[int, int], name: str) -> np.ndarray:
    """``x`` as a float array of ``shape``; ValueError otherwise."""
    x = np.asarray(x, float)
    if x.shape != shape:
        raise ValueError(f"{name} must be (B, 2) = {shape}; got {x.shape}")
    return x
