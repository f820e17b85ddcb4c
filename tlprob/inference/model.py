"""The one generative model: actions from the human policy, states by the paper's kinematics.

:func:`trajectory_model` is a Pyro model. At every step ``k`` the HV's action is a ``pyro.sample``
site ``a_k`` drawn from the policy network (an MDN: the stochastic action prior; a deterministic
policy: a point mass), the state advances by eq. 6-7 with the speed kept >= 0, the action
bounded and no acceleration past the policy's fastest training speed (:func:`tlprob.dynamics.kinematics`), and,
when measurements are given, ``obs_k`` scores the new state under the tracker's
measurement model. The front vehicle (FV) is either known over the horizon (teacher forcing) or
rolled out alongside with its own policy (the paper uses f_d^NoFV), as sites ``fv_a_k``.

The same model serves training (actions observed: its log-likelihood is the training objective,
:func:`sequence_log_likelihood` computes it vectorised and a test proves the two equal),
forecasting (particles under ``pyro.plate("particles")``) and filtering (observations given).

Shapes: B vehicles, P particles, H history samples, F steps; states inside are ``(P, B)`` (or
``(B,)`` without particles); all quantities in SI units.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine

from tlprob.data.schema import NOMINAL_VEHICLE_LENGTH
from tlprob.dynamics import advance, kinematics, select_behind_line
from tlprob.policy.features import Variant, dynamic_size
from tlprob.policy.networks import INTENT_GO, INTENT_STOP, PolicyNet


def hv_context(net: PolicyNet, d, v, fv_present, fv_d, fv_v, tl_phase, tl_elapsed, tod):
    """Context features of the HV at one step from its state and the FV's (range = d - fv_d - length)."""
    r = d - fv_d - NOMINAL_VEHICLE_LENGTH
    rr = fv_v - v
    return net.normaliser.context(net.config.variant, d, v, fv_present, r, rr, tl_phase, tl_elapsed, tod)


@dataclass
class RolloutInputs:
    """What a rollout of B vehicles starts from (tensors, SI units).

    Attributes:
        d_hist, v_hist: (B, H) HV history, oldest first; the last sample is the origin t0.
        tl_phase, tl_elapsed: (B, F) signal phase (int codes) and elapsed time at t0 + k·dt, or
            (P, B, F) with one signal future per particle (when V2I data is missing and switch times
            are sampled).
        tod: (B,) time of day, h.
        fv_present: (B,) an FV at t0, or (B, F) per step when ``fv_future`` is given.
        fv_d_hist, fv_v_hist: (B, H) the FV's own history (any values where absent).
        fv_future: optional ``(fv_d, fv_v)`` (B, F) known FV states at t0 + k·dt (teacher forcing).
        x0_cov: optional (B, 2, 2) covariance of ``[d, v]`` at t0 (the tracker's); the rollout then
            starts from a draw of it (site ``x0``), shifting the whole history.
        fv_length: optional (B,) m, the FV's length: the HV's range is ``d - fv_d - fv_length``
            (None: :data:`~tlprob.data.schema.NOMINAL_VEHICLE_LENGTH`).
        p_stop: optional (B,) prior P(stop) of the drivers deciding at a yellow light at t0 (the
            decision model's), NaN for the others: their intent is drawn from it (site ``intent``).
    """

    d_hist: torch.Tensor
    v_hist: torch.Tensor
    tl_phase: torch.Tensor
    tl_elapsed: torch.Tensor
    tod: torch.Tensor
    fv_present: torch.Tensor
    fv_d_hist: torch.Tensor | None = None
    fv_v_hist: torch.Tensor | None = None
    fv_future: tuple[torch.Tensor, torch.Tensor] | None = None
    x0_cov: torch.Tensor | None = None
    fv_length: torch.Tensor | None = None
    p_stop: torch.Tensor | None = None

    @property
    def batch(self) -> int:
        """B, the vehicles rolled out."""
        return self.d_hist.shape[0]


def lstm_start(net: PolicyNet, d_hist: torch.Tensor, v_hist: torch.Tensor, d0: torch.Tensor, v0: torch.Tensor, fused):
    """LSTM state after the history: ``hist`` (B, H-1) read once per vehicle, then the origin state
    ``d0, v0`` (..., B) (one per particle when the start is drawn) read by every particle."""
    B, n = d_hist.shape
    _, (h, c) = net.encode(net.normaliser.state(d_hist, v_hist))  # (2, B, H)
    shape = d0.shape
    lift = (2,) + (1,) * (len(shape) - 1) + (B, h.shape[-1])  # (2, [1,] B, H) broadcasts over particles
    hc = (h.reshape(lift).expand((2,) + shape + h.shape[-1:]), c.reshape(lift).expand((2,) + shape + c.shape[-1:]))
    return net.step(torch.stack([d0, v0], -1), hc, fused)


def rollout_plates(batch: int, particles: int | None):
    """The plates of :func:`trajectory_model`: vehicles (dim -1) and, with ``particles``, particles (dim -2)."""
    particle_plate = pyro.plate("particles", particles, dim=-2) if particles else nullcontext()
    return pyro.plate("vehicles", batch, dim=-1), particle_plate


def start_state(inputs: RolloutInputs, shape: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(d, v)`` at t0 of shape ``shape`` (``(P, B)`` or ``(B,)``), inside :func:`rollout_plates`: the last
    history sample, or with ``inputs.x0_cov`` a draw of the tracker's state distribution (site ``x0``)."""
    B = inputs.batch
    d, v = inputs.d_hist[:, -1].expand(shape), inputs.v_hist[:, -1].expand(shape)
    if inputs.x0_cov is not None:
        x0 = pyro.sample("x0", dist.MultivariateNormal(torch.zeros(B, 2), covariance_matrix=inputs.x0_cov))
        d, v = d + x0[..., 0], torch.clamp(v + x0[..., 1], min=0.0)
    return d, v


def draw_intent(net: PolicyNet, inputs: RolloutInputs, shape: tuple[int, ...]) -> torch.Tensor | None:
    """The intent input of shape ``shape`` (``(P, B)`` or ``(B,)``), inside :func:`rollout_plates`: for the
    vehicles with a finite ``inputs.p_stop``, site ``intent`` ~ Bernoulli(P(stop)) once per particle,
    :data:`~tlprob.policy.networks.INTENT_STOP` where it is 1 and ``INTENT_GO`` where 0; 0 for the other
    vehicles (their prior is a point mass on 0). None where the net has no intent input or no vehicle decides.

    The site may be enumerated (``config_enumerate``, ``TraceEnum_ELBO``): the input then carries the
    enumeration dimension on the left, and a vehicle that does not decide counts once (its point mass), so
    the model's marginal likelihood is :func:`intent_marginal`'s."""
    if not net.config.intent or inputs.p_stop is None or not bool(torch.isfinite(inputs.p_stop).any()):
        return None
    decides = torch.isfinite(inputs.p_stop)
    z = pyro.sample(
        "intent", dist.Bernoulli(probs=torch.where(decides, inputs.p_stop, torch.zeros_like(inputs.p_stop)))
    )
    intent = torch.where(decides, torch.where(z > 0.5, INTENT_STOP, INTENT_GO), 0.0)
    return intent.expand(torch.broadcast_shapes(intent.shape, shape))


def static_shares(net: PolicyNet, inputs: RolloutInputs) -> tuple[torch.Tensor, torch.Tensor]:
    """The context known in advance (TL, TOD) in the head's first layer, for the whole horizon, as
    seen before and behind the stop line: ``(ahead, behind)``, each ``(F, [P,] B, mlp_hidden)`` (step
    first), bias included. A step picks one per particle and adds the dynamic blocks' share (FV, SL)."""
    variant = net.config.variant
    static = net.normaliser.context_static(variant, inputs.tl_phase, inputs.tl_elapsed, inputs.tod[:, None]).movedim(
        -2, 0
    )
    ahead = net.project_context(static, first=dynamic_size(variant))
    behind = net.project_context(net.normaliser.behind_static(variant, static), first=dynamic_size(variant))
    return ahead, behind


def rolls_fv(hv: PolicyNet, fv: PolicyNet | None, inputs: RolloutInputs) -> bool:
    """Whether :func:`trajectory_model` rolls a front vehicle out alongside the HV: a policy ``fv`` is given,
    some vehicle of ``inputs`` has a front vehicle whose future is not known (``inputs.fv_future`` None), and
    the HV's policy reads a front vehicle (NoFV and NoFVTL HVs forecast without one)."""
    return (
        inputs.fv_future is None
        and fv is not None
        and Variant(hv.config.variant).reads_fv
        and bool(inputs.fv_present.any())
    )


def trajectory_model(
    hv: PolicyNet,
    inputs: RolloutInputs,
    steps: int,
    dt: float,
    fv: PolicyNet | None = None,
    actions: torch.Tensor | None = None,
    observations: torch.Tensor | None = None,
    obs_sigma: tuple[float, float] = (1.0, 0.1),
    particles: int | None = None,
) -> dict[str, torch.Tensor]:
    """The sequential generative model of HV (and FV) trajectories.

    Args:
        hv: the HV policy (any variant; MDN or deterministic head).
        inputs: starting histories and the signal over the horizon.
        steps: forecast steps F.
        dt: step, s.
        fv: policy rolling the FV out (:func:`rolls_fv`: where an FV is present, ``inputs.fv_future`` is
            None and ``hv`` reads a front vehicle; an FV that the HV's policy does not read is not rolled out).
        actions: (B, F) observed HV actions, m/s² (training / scoring); None to sample.
        observations: (B, F, 2) measured ``[d, v]`` at t0 + (k+1)·dt, NaN where not measured.
        obs_sigma: measurement standard deviations of d (m) and v (m/s).
        particles: draw this many particles per vehicle (plate ``particles``, dim -2).

    Returns:
        ``d``, ``v`` (…, F) states at t0 + (k+1)·dt, ``a`` (…, F) applied actions, with an FV rolled
        out ``fv_d``, ``fv_v`` (NaN for vehicles without a front vehicle), and where intents were drawn
        (:func:`draw_intent`) ``intent`` (…); ``…`` is (P, B) with particles, else (B,).
    """
    B = inputs.batch
    shape = (particles, B) if particles else (B,)
    vehicle_plate, particle_plate = rollout_plates(B, particles)
    with vehicle_plate, particle_plate:
        d, v = start_state(inputs, shape)
        intent = draw_intent(hv, inputs, shape)
        fused = hv.fused_lstm(raw_state=True)  # the LSTM reads [d, v] in SI units: no per-step normalisation
        v_start = v
        h, hc = lstm_start(hv, inputs.d_hist[:, :-1], inputs.v_hist[:, :-1], d, v, fused)
        uses_tl = Variant(hv.config.variant).reads_tl
        weights = hv.head_weights()
        ahead, behind = static_shares(hv, inputs)
        intent_share = None if intent is None else hv.intent_share(intent, weights)  # the same at every step

        rolled_fv = rolls_fv(hv, fv, inputs)
        if rolled_fv:
            f_fused = fv.fused_lstm(raw_state=True)
            f_d, f_v = inputs.fv_d_hist[:, -1].expand(shape), inputs.fv_v_hist[:, -1].expand(shape)
            fh, fhc = lstm_start(fv, inputs.fv_d_hist[:, :-1], inputs.fv_v_hist[:, :-1], f_d, f_v, f_fused)
            # the FV's own front vehicle is unknown: its FV block (if it has one) is the flag and zeros
            f_uses_tl = Variant(fv.config.variant).reads_tl
            f_weights = fv.head_weights()
            f_ahead, f_behind = static_shares(fv, inputs)
        out = {"d": [], "v": [], "fv_d": [], "fv_v": []}
        no_fv = torch.zeros(shape, dtype=torch.bool)
        fv_length = NOMINAL_VEHICLE_LENGTH if inputs.fv_length is None else inputs.fv_length
        for k in pyro.markov(range(steps)):
            share = select_behind_line(d, behind[k], ahead[k]) if uses_tl else ahead[k]
            if inputs.fv_future is not None:  # the FV known over the horizon
                present = inputs.fv_present[..., k] if inputs.fv_present.dim() == 2 else inputs.fv_present
                present, f_d_k, f_v_k = present.expand(shape), inputs.fv_future[0][..., k], inputs.fv_future[1][..., k]
            elif rolled_fv:
                present, f_d_k, f_v_k = inputs.fv_present.expand(shape), f_d, f_v
            else:  # no front vehicle anywhere: its block is the flag and zeros (the states are not read)
                present, f_d_k, f_v_k = no_fv, d, v
            dynamic = hv.normaliser.context_dynamic(hv.config.variant, d, v, present, d - f_d_k - fv_length, f_v_k - v)
            share = share + hv.project_context(dynamic, bias=False, weights=weights)
            if intent_share is not None:
                share = share + intent_share
            a = pyro.sample(
                f"a_{k}",
                hv.distribution(h, projected=share, weights=weights),
                obs=None if actions is None else actions[..., k],
            )
            if rolled_fv:
                f_share = select_behind_line(f_d, f_behind[k], f_ahead[k]) if f_uses_tl else f_ahead[k]
                f_dynamic = fv.normaliser.context_dynamic(
                    fv.config.variant, f_d, f_v, no_fv, f_d, f_v
                )  # its FV: unknown
                f_share = f_share + fv.project_context(f_dynamic, bias=False, weights=f_weights)
                with poutine.mask(mask=inputs.fv_present):
                    fa = pyro.sample(f"fv_a_{k}", fv.distribution(fh, projected=f_share, weights=f_weights))
                f_d, f_v = advance(f_d, f_v, fa, dt, fv.normaliser.v_max)
                fh, fhc = fv.step(torch.stack([f_d, f_v], -1), fhc, f_fused)
                out["fv_d"].append(f_d)
                out["fv_v"].append(f_v)
            d, v = advance(d, v, a, dt, hv.normaliser.v_max)
            if observations is not None:
                z = observations[..., k, :]  # a component not measured is NaN and does not count
                seen = torch.isfinite(z).expand(shape + (2,))
                pyro.sample(
                    f"obs_{k}",
                    dist.Normal(torch.stack([d, v], -1), torch.tensor(obs_sigma)).mask(seen).to_event(1),
                    obs=torch.nan_to_num(z),
                )
            h, hc = hv.step(torch.stack([d, v], -1), hc, fused)
            out["d"].append(d)
            out["v"].append(v)
    result = {k: torch.stack(x, -1) for k, x in out.items() if x}
    for k in ("fv_d", "fv_v") if rolled_fv else ():  # no FV, no FV trajectory
        result[k] = torch.where(inputs.fv_present[:, None], result[k], torch.nan)
    if intent is not None:
        result["intent"] = intent
    # the actions applied, (v' - v) / dt of every step (kinematics' a_eff), all at once
    result["a"] = torch.diff(result["v"], dim=-1, prepend=v_start.unsqueeze(-1)) / dt
    return result


@dataclass
class TeacherBatch:
    """Training sequences (tensors): history, observed actions and the context over the horizon.

    Attributes:
        d_hist, v_hist: (B, H) HV history (m, m/s); actions: (B, F) a_k = (v_{k+1} - v_k)/dt, m/s².
        fv_present, fv_d, fv_v: (B, F) the FV at t0 + k·dt from the data.
        tl_phase, tl_elapsed: (B, F); tod: (B,).
        intent: (B,) the hindsight intent of a driver deciding at a yellow light at t0, the outcome
            that followed (:data:`~tlprob.policy.networks.INTENT_STOP` or ``INTENT_GO``), 0 for every
            other sequence; read by policies with the intent input only.
    """

    d_hist: torch.Tensor
    v_hist: torch.Tensor
    actions: torch.Tensor
    fv_present: torch.Tensor
    fv_d: torch.Tensor
    fv_v: torch.Tensor
    tl_phase: torch.Tensor
    tl_elapsed: torch.Tensor
    tod: torch.Tensor
    intent: torch.Tensor

    def inputs(self) -> RolloutInputs:
        """The same sequences as rollout inputs with the FV known (teacher forcing)."""
        return RolloutInputs(
            self.d_hist,
            self.v_hist,
            self.tl_phase,
            self.tl_elapsed,
            self.tod,
            self.fv_present,
            fv_future=(self.fv_d, self.fv_v),
        )

    def index(self, idx) -> TeacherBatch:
        """The sequences selected by ``idx`` (integer index, slice or boolean mask over B), every field alike."""
        return TeacherBatch(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def teacher_forced_outputs(net: PolicyNet, batch: TeacherBatch, dt: float):
    """LSTM outputs and contexts of every step of ``batch``, vectorised over steps.

    The future states are integrated from the observed actions with :func:`kinematics`, exactly as
    :func:`trajectory_model` does, so both score the same thing.

    Returns:
        ``(h, context)``: ``(B, F, H)`` and ``(B, F, C)`` (``C + 1`` with the intent input, last).
    """
    d, v = batch.d_hist[:, -1], batch.v_hist[:, -1]
    ds, vs = [d], [v]
    for k in range(batch.actions.shape[1] - 1):
        d, v, _ = kinematics(d, v, batch.actions[:, k], dt, net.normaliser.v_max)
        ds.append(d)
        vs.append(v)
    fut_d, fut_v = torch.stack(ds, 1), torch.stack(vs, 1)  # (B, F): states at t0 + k·dt
    seq_d = torch.cat([batch.d_hist[:, :-1], fut_d], 1)
    seq_v = torch.cat([batch.v_hist[:, :-1], fut_v], 1)
    out, _ = net.encode(net.normaliser.state(seq_d, seq_v))
    H = batch.d_hist.shape[1]
    h = out[:, H - 1 :]
    ctx = hv_context(
        net,
        fut_d,
        fut_v,
        batch.fv_present,
        batch.fv_d,
        batch.fv_v,
        batch.tl_phase,
        batch.tl_elapsed,
        batch.tod[:, None].expand_as(fut_d),
    )
    if net.config.intent:  # the intent input, after the context
        ctx = torch.cat([ctx, batch.intent[:, None, None].expand(ctx.shape[:-1] + (1,)).to(ctx.dtype)], -1)
    return h, ctx


def step_log_likelihood(net: PolicyNet, batch: TeacherBatch, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """log p(a_k | history, context) per step, ``(B, F)`` (nats; MDN heads), and the contexts ``(B, F, C)``."""
    h, ctx = teacher_forced_outputs(net, batch, dt)
    return net.log_prob(h, ctx, batch.actions), ctx


def intent_marginal(
    net: PolicyNet, batch: TeacherBatch, dt: float, p_stop: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The intent of each sequence marginalised exactly, for a policy that reads one (MDN head).

    Args:
        p_stop: (B,) the prior P(stop) of the sequences whose driver decides at t0 (the decision model's),
            NaN for the others (their intent input is 0, as :func:`draw_intent` gives them).

    Returns:
        ``(log_marginal, posterior, per_intent)``: log Σ_z p(z) p(a_0..a_{F-1} | history, context, z) per
        sequence (B,) nats (the likelihood with intent 0 where no driver decides: what ``TraceEnum_ELBO``
        gives for :func:`trajectory_model` with the ``intent`` site enumerated, tested); the posterior
        P(stop | a_0..a_k) after each step's action (B, F) (the policy is causal: a prefix of the sequence
        scores as the sequence would), NaN where no driver decides; and log p(a_k | ..., z) of each step
        under ``z`` = stop, go, none (B, F, 3).
    """
    if not net.config.intent:
        raise ValueError("intent_marginal needs a policy with the intent input (PolicyConfig.intent)")
    h, ctx = teacher_forced_outputs(net, batch, dt)
    with_intent = lambda z: torch.cat([ctx[..., :-1], torch.full_like(ctx[..., -1:], z)], -1)
    per_intent = torch.stack(
        [net.log_prob(h, with_intent(z), batch.actions) for z in (INTENT_STOP, INTENT_GO, 0.0)], -1
    )
    decides = torch.isfinite(p_stop)
    p = torch.where(decides, p_stop, torch.full_like(p_stop, 0.5)).clamp(1e-12, 1 - 1e-12)
    joint = per_intent[..., :2].cumsum(1) + torch.stack([torch.log(p), torch.log1p(-p)], -1)[:, None]  # (B, F, 2)
    total = torch.logsumexp(joint, -1)
    log_marginal = torch.where(decides, total[:, -1], per_intent[..., 2].sum(1))
    posterior = torch.where(decides[:, None], torch.exp(joint[..., 0] - total), torch.nan)
    return log_marginal, posterior, per_intent


def step_squared_error(net: PolicyNet, batch: TeacherBatch, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(a_k - f_d)² per step, ``(B, F)`` ((m/s²)²), and the contexts ``(B, F, C)``."""
    h, ctx = teacher_forced_outputs(net, batch, dt)
    return (net.mean_action(h, ctx) - batch.actions) ** 2, ctx


def sequence_log_likelihood(net: PolicyNet, batch: TeacherBatch, dt: float) -> torch.Tensor:
    """log p(a_0..a_{F-1} | history, context) per sequence, (B,): the MDN training objective (eq. 5)."""
    return step_log_likelihood(net, batch, dt)[0].sum(-1)


def sequence_squared_error(net: PolicyNet, batch: TeacherBatch, dt: float) -> torch.Tensor:
    """Sum over steps of (a_k - f_d)², (B,): the deterministic training objective (eq. 4)."""
    return step_squared_error(net, batch, dt)[0].sum(-1)
