"""Policy networks, the Pyro generative model, kinematics and model files."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from pyro import poutine
from pyro.infer import TraceEnum_ELBO, config_enumerate
from pyro.poutine.util import site_is_subsample

from tlprob.data.schema import Phase
from tlprob.dynamics import A_MAX, A_MIN, A_REQ_CAP
from tlprob.errors import DataError
from tlprob.inference.model import (
    RolloutInputs,
    TeacherBatch,
    intent_marginal,
    sequence_log_likelihood,
    sequence_squared_error,
    trajectory_model,
)
from tlprob.policy.features import (
    RED_ONSET_S,
    VARIANTS,
    Normaliser,
    context_size,
)
from tlprob.policy.modelfile import load_policy, save_policy
from tlprob.policy.networks import PolicyConfig, PolicyNet

NORM = Normaliser(80.0, 80.0, 8.0, 7.5, 30.0, 25.0, -2.0, 6.0, 24.0, 17.0, -0.1, 1.1)


def _net(variant="All", head="mdn", seed=0):
    torch.manual_seed(seed)
    return PolicyNet(PolicyConfig(variant=variant, head=head), NORM)


def _batch(B=6, H=10, F=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    v_hist = 5 + 5 * torch.rand(B, H, generator=g)
    d_hist = 120 - torch.cumsum(v_hist * 0.2, 1)
    return TeacherBatch(
        d_hist,
        v_hist,
        0.8 * torch.randn(B, F, generator=g),
        torch.rand(B, F, generator=g) > 0.4,
        d_hist[:, -1:] - 25 - torch.arange(F) * 1.0,
        torch.full((B, F), 6.0),
        torch.randint(0, 4, (B, F), generator=g),
        30 * torch.rand(B, F, generator=g),
        24 * torch.rand(B, generator=g),
        torch.randint(-1, 2, (B,), generator=g).float(),
    )


@pytest.mark.parametrize("variant, size", [("All", 12), ("NoFV", 9), ("NoTL", 6), ("NoFVTL", 3)])
def test_context_variants_and_explicit_absence(variant, size):
    assert context_size(variant) == size
    red, no_data = int(Phase.R), int(Phase.NO_DATA)
    nan = float("nan")
    d, v = torch.tensor([40.0, 25.0, -8.0, -2.0]), torch.tensor([16.0, 10.0, 12.0, 3.0])
    ctx = NORM.context(
        variant,
        d,
        v,
        torch.tensor([True, False, False, False]),
        torch.tensor([30.0, nan, nan, nan]),
        torch.tensor([-2.0, nan, nan, nan]),
        torch.tensor([red, no_data, red, red]),
        torch.tensor([10.0, nan, 10.0, 10.0]),
        torch.tensor([8.0, 8.0, 8.0, 8.0]),
    )
    assert ctx.shape == (4, size) and torch.isfinite(ctx).all()
    n_fv = 3 if variant in ("All", "NoTL") else 0
    if n_fv:  # absent FV: the flag and zeros, not a gap that looks real
        assert ctx[1, :3].tolist() == [0.0, 0.0, 0.0] and ctx[0, 0] == 1.0
    # stop line: v²/(2d) over the cap ahead of the line (16²/80 = 3.2 m/s², 10²/50 = 2 m/s²), 0 behind it
    torch.testing.assert_close(ctx[:, n_fv], torch.tensor([3.2, 2.0, 0.0, 0.0]) / A_REQ_CAP)
    if variant in ("All", "NoFV"):
        tl = ctx[:, n_fv + 1 : n_fv + 7]
        assert tl[0].tolist()[:3] == [0.0, 0.0, 1.0] and tl[0, 5] == 0.0  # red ahead
        assert tl[1].tolist() == [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]  # no V2I data: the flag and zeros
        assert tl[2].tolist() == [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # past the line: the red is behind it
        assert torch.equal(tl[3], tl[2])
    assert torch.equal(ctx[:, -2:], ctx[:1, -2:].expand(4, 2))  # time of day


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-30.0, 200.0), st.sampled_from(list(Phase)), st.floats(0.0, 150.0)), min_size=1, max_size=8
    )
)
def test_signal_change_marks_yellow_and_fresh_red_ahead_of_the_line_from_the_context_alone(steps):
    """The loss weight's marker: yellow, or red that began less than RED_ONSET_S ago, for a vehicle before
    its line; read from the policy's context (so nothing the policy cannot see), absent without the TL block."""
    steps = [(d, ph, el) for d, ph, el in steps if abs(el - RED_ONSET_S) > 1e-3]  # float32 round-off at the edge
    if not steps:
        return
    d, phase, elapsed = (torch.tensor(x) for x in zip(*steps))
    expected = (d > 0) & ((phase == Phase.Y) | ((phase == Phase.R) & (elapsed < RED_ONSET_S)))
    for variant in VARIANTS:
        ctx = NORM.context(
            variant,
            d,
            torch.full_like(d, 10.0),
            torch.zeros_like(d, dtype=torch.bool),
            torch.full_like(d, float("nan")),
            torch.full_like(d, float("nan")),
            phase,
            elapsed,
            torch.full_like(d, 8.0),
        )
        marked = NORM.signal_change(variant, ctx)
        assert marked.tolist() == (expected.float() if variant in ("All", "NoFV") else torch.zeros_like(d)).tolist()


@pytest.mark.parametrize("head", ["mdn", "det"])
def test_signal_weight_weighs_only_the_marked_steps_of_tl_aware_policies(head):
    from tlprob.inference.train import SIGNAL_WEIGHT, TrainConfig, loss_sum

    batch = _batch(B=40, F=12)
    for variant in VARIANTS:
        net = _net(variant, head)
        plain, w3, w5 = (loss_sum(net, batch, 0.2, w).item() for w in (1.0, 3.0, 5.0))
        objective = (
            -sequence_log_likelihood(net, batch, 0.2) if head == "mdn" else sequence_squared_error(net, batch, 0.2)
        )
        assert plain == objective.sum().item()  # unweighted: the training loss is eq. 4 / eq. 5 (and the Pyro model's)
        if variant in ("NoTL", "NoFVTL"):  # cannot see the signal: weighting changes nothing
            assert plain == w3 == w5
        else:  # linear in the weight, through the marked steps' loss
            assert w5 - plain == pytest.approx(2 * (w3 - plain), rel=1e-4) and w3 != plain
    assert TrainConfig().for_head(head).signal_weight == SIGNAL_WEIGHT[head]
    assert TrainConfig(signal_weight=2.0).for_head(head).signal_weight == 2.0
    with pytest.raises(ValueError, match="signal_weight"):
        TrainConfig(signal_weight=0.0)


def test_crossing_the_line_switches_the_signal_off_at_every_step_of_a_rollout():
    """A rollout applies the behind-the-line encoding from the step its own state crosses the line."""
    phase = torch.full((2, 6), int(Phase.R))
    static = NORM.context_static("All", phase, torch.full((2, 6), 3.0), torch.full((2, 1), 8.0))
    d = torch.tensor([[5.0, -6.0], [0.0, 0.1]])  # (particles, vehicles) at one step
    out = NORM.behind_line("All", static[:, 0], d)
    assert out.shape == (2, 2, 8)
    assert out[0, 0, :6].tolist() == [0.0, 0.0, 1.0, out[0, 0, 3].item(), 0.0, 0.0]
    assert out[0, 1, :6].tolist() == [0.0, 0.0, 0.0, 0.0, 0.0, 1.0] and out[1, 0, 5] == 1.0 and out[1, 1, 5] == 0.0
    tod_only = NORM.context_static("NoTL", phase, torch.full((2, 6), 3.0), torch.full((2, 1), 8.0))[:, 0]
    assert NORM.behind_line("NoTL", tod_only, d) is tod_only  # no TL block: nothing to switch off


def test_step_by_step_lstm_equals_the_fused_one():
    net = _net()
    states = torch.randn(5, 14, 2)
    out, (h, c) = net.encode(states)
    _, hc = net.encode(states[:, :6])
    for t in range(6, 14):
        top, hc = net.step(states[:, t], hc)
        torch.testing.assert_close(top, out[:, t], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(torch.stack(hc[1]), c, atol=1e-5, rtol=1e-5)


def test_mixture_log_prob_is_stable_and_correct():
    net = _net()
    h, ctx = torch.randn(7, net.config.lstm_hidden) * 50, torch.randn(7, context_size("All")) * 50  # saturating inputs
    a = torch.tensor([-9.0, -3.0, 0.0, 0.0, 1.0, 3.9, 20.0])
    lp = net.log_prob(h, ctx, a)
    assert torch.isfinite(lp).all()
    torch.testing.assert_close(lp, net.distribution(h, ctx).log_prob(a), atol=1e-4, rtol=1e-5)
    assert (net.head(h, ctx)["scale"] >= net.config.scale_floor).all()


@pytest.mark.parametrize("d0", [110.0, 6.0])  # far from the line, and crossing it during the sequence
def test_pyro_log_likelihood_equals_the_training_objective(d0):
    net, batch = _net(), _batch()
    batch.d_hist = batch.d_hist - batch.d_hist[:, -1:] + d0
    trace = poutine.trace(trajectory_model).get_trace(
        net, batch.inputs(), batch.actions.shape[1], 0.2, actions=batch.actions
    )
    sites = [n for n, s in trace.nodes.items() if s["type"] == "sample" and not site_is_subsample(s)]
    assert sites == [f"a_{k}" for k in range(batch.actions.shape[1])] and all(
        trace.nodes[s]["is_observed"] for s in sites
    )
    torch.testing.assert_close(
        trace.log_prob_sum(), sequence_log_likelihood(net, batch, 0.2).sum(), atol=1e-3, rtol=1e-5
    )


def test_enumerating_the_intent_in_the_pyro_model_gives_the_exact_marginal_and_posterior():
    """With the intent site enumerated (config_enumerate, TraceEnum_ELBO, no guide), the model's loss is
    -Σ log Σ_z p(z) p(a | z) of intent_marginal, and its marginal of the site is intent_marginal's
    posterior; a driver who does not decide (NaN prior) counts once, with intent 0."""
    torch.manual_seed(3)
    net = PolicyNet(PolicyConfig(variant="All", head="mdn", intent=True), NORM)
    batch = _batch()
    batch.intent = torch.zeros(6)
    p_stop = torch.tensor([0.3, float("nan"), 0.9, 0.05, float("nan"), 0.6])
    inputs = replace(batch.inputs(), p_stop=p_stop)
    model = config_enumerate(trajectory_model, default="parallel")
    args = (net, inputs, batch.actions.shape[1], 0.2)
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    loss = elbo.differentiable_loss(model, lambda *a, **k: None, *args, actions=batch.actions)
    log_marginal, posterior, per_intent = intent_marginal(net, batch, 0.2, p_stop)
    torch.testing.assert_close(loss, -log_marginal.sum(), atol=1e-3, rtol=1e-5)
    marginal = elbo.compute_marginals(model, lambda *a, **k: None, *args, actions=batch.actions)["intent"]
    decides = torch.isfinite(p_stop)
    torch.testing.assert_close(marginal.probs[decides], posterior[decides, -1], atol=1e-5, rtol=1e-4)
    # after 5 of the 12 steps: the model of the first 5
    short = TeacherBatch(*(x[:, :5] if x.dim() == 2 and x.shape[1] == 12 else x for x in vars(batch).values()))
    prefix = elbo.compute_marginals(
        model, lambda *a, **k: None, net, replace(short.inputs(), p_stop=p_stop), 5, 0.2, actions=short.actions
    )["intent"]
    torch.testing.assert_close(prefix.probs[decides], posterior[decides, 4], atol=1e-5, rtol=1e-4)
    assert torch.isnan(posterior[~decides]).all()
    # the go branch is what a hindsight label of go scores
    batch.intent = torch.full((6,), -1.0)
    torch.testing.assert_close(per_intent[..., 1].sum(1), sequence_log_likelihood(net, batch, 0.2))


@settings(max_examples=15, deadline=None)
@given(st.floats(0.0, 30.0), st.floats(40.0, 400.0), st.sampled_from(VARIANTS), st.integers(0, 2**16))
def test_shipped_policies_keep_speeds_physical_at_any_horizon(v0, d0, variant, seed):
    """A free-road start at up to 30 m/s at green, rolled out 60 s: the deterministic policies and the
    MDN particles never go faster than the start or the policy's fastest training speed, whichever
    is higher, and every applied action is within [A_MIN, A_MAX]."""
    from tlprob import Forecaster, ForecastRequest

    H, F, dt = 10, 300, 0.2
    request = ForecastRequest.from_arrays(
        d0 + v0 * dt * np.arange(H - 1, -1, -1),
        np.full(H, v0),
        12.0,
        tl_phase=np.zeros((1, F), np.int64),
        tl_elapsed=10.0 + dt * np.arange(F)[None],
    )
    forecaster = Forecaster(variant=variant)
    v_max = forecaster._net("det", variant).normaliser.v_max
    assert np.isfinite(v_max)
    for result in (
        forecaster.most_probable(request, horizon=F * dt),
        forecaster.forecast(request, horizon=F * dt, n_particles=20, seed=seed),
    ):
        assert result.v.max() <= max(v0, v_max) + 1e-3
        assert (result.a >= A_MIN - 1e-3).all() and (result.a <= A_MAX + 1e-3).all()


def test_deterministic_rollout_equals_the_closed_form_of_eq_8():
    """With a constant action the paper's eq. 8 sums to d_N = d_0 - v_0 T - a T²/2, v_N = v_0 + a T."""
    net = _net(head="det")
    with torch.no_grad():
        net.mlp[-1].weight.zero_()
        net.mlp[-1].bias.fill_((-1.5 - NORM.a_mean) / NORM.a_std)  # f_d = -1.5 m/s² everywhere
    b = _batch(B=2, F=20)
    inputs = RolloutInputs(b.d_hist, b.v_hist, b.tl_phase, b.tl_elapsed, b.tod, torch.zeros(2, dtype=torch.bool))
    out = trajectory_model(net, inputs, 20, 0.2)
    T = 0.2 * torch.arange(1, 21)
    d0, v0 = b.d_hist[:, -1:], b.v_hist[:, -1:]
    v_expected = torch.clamp(v0 - 1.5 * T, min=0)
    t_stop = v0 / 1.5
    d_expected = torch.where(T < t_stop, d0 - v0 * T + 0.75 * T**2, d0 - v0 * t_stop + 0.75 * t_stop**2)
    torch.testing.assert_close(out["v"], v_expected, atol=1e-4, rtol=1e-5)
    # the step in which the vehicle comes to rest integrates the clamped speed by the trapezoid rule
    assert torch.allclose(out["d"], d_expected, atol=0.05)
    torch.testing.assert_close(out["d"][:, :8], d_expected[:, :8], atol=1e-4, rtol=1e-5)


def test_particles_and_fv_rollout_shapes_and_physics():
    net, fv = _net(), _net("NoFV", seed=1)
    b = _batch(B=3, F=15)
    inputs = RolloutInputs(
        b.d_hist,
        b.v_hist,
        b.tl_phase,
        b.tl_elapsed,
        b.tod,
        torch.tensor([True, False, True]),
        b.d_hist - 30,
        b.v_hist,
        x0_cov=torch.diag(torch.tensor([0.04, 0.01])).expand(3, 2, 2),
    )
    trace = poutine.trace(trajectory_model).get_trace(net, inputs, 15, 0.2, fv=fv, particles=50)
    out = trace.nodes["_RETURN"]["value"]
    assert out["d"].shape == out["fv_d"].shape == (50, 3, 15)
    assert (out["v"] >= 0).all() and (out["a"] >= A_MIN - 1e-5).all()
    assert trace.nodes["x0"]["value"].shape == (50, 3, 2) and trace.nodes["fv_a_0"]["value"].shape == (50, 3)
    torch.manual_seed(3)
    again = trajectory_model(net, inputs, 15, 0.2, fv=fv, particles=50)
    torch.manual_seed(3)
    torch.testing.assert_close(trajectory_model(net, inputs, 15, 0.2, fv=fv, particles=50)["d"], again["d"])


def test_model_files_round_trip_and_refuse_bad_files(tmp_path):
    net = _net("NoTL")
    save_policy(net, tmp_path / "m", dt=0.2, fingerprint="abc", metrics={"val": 1.0})
    back, meta = load_policy(tmp_path / "m")
    h, ctx = torch.randn(4, net.config.lstm_hidden), torch.randn(4, context_size("NoTL"))
    torch.testing.assert_close(back.log_prob(h, ctx, torch.zeros(4)), net.log_prob(h, ctx, torch.zeros(4)))
    assert meta["training_fingerprint"] == "abc" and meta["config"]["variant"] == "NoTL"

    weights = (tmp_path / "m.safetensors").read_bytes()
    (tmp_path / "m.safetensors").write_bytes(weights[: len(weights) // 2])  # truncated
    with pytest.raises(DataError, match="rule: bad_model_file"):
        load_policy(tmp_path / "m")
    (tmp_path / "m.safetensors").write_bytes(weights[:-9] + b"\x00" * 9)  # corrupt
    with pytest.raises(DataError, match="do not match the hash"):
        load_policy(tmp_path / "m")
    (tmp_path / "m.safetensors").write_bytes(weights)
    meta_json = json.loads((tmp_path / "m.json").read_text())
    meta_json["config"]["lstm_hidden"] = 7  # mismatched architecture
    (tmp_path / "m.json").write_text(json.dumps(meta_json))
    with pytest.raises(DataError, match="do not fit the architecture"):
        load_policy(tmp_path / "m")
    (tmp_path / "m.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        load_policy(tmp_path / "m")
    with pytest.raises(DataError, match="model config not found"):
        load_policy(tmp_path / "nothing")
    import pickle

    (tmp_path / "p.safetensors").write_bytes(pickle.dumps({"weight": np.zeros(3)}))  # a pickle is never loaded
    meta_json = json.loads(json.dumps(meta))
    import hashlib

    meta_json["weights_sha256"] = hashlib.sha256((tmp_path / "p.safetensors").read_bytes()).hexdigest()
    (tmp_path / "p.json").write_text(json.dumps(meta_json))
    with pytest.raises(DataError, match="cannot read safetensors"):
        load_policy(tmp_path / "p")


def test_training_reduces_the_loss_and_resumes_identically(tmp_path):
    from tlprob.inference.train import TrainConfig, train_policy

    data = {"train": [_batch(B=300, F=8, seed=1), _batch(B=200, F=3, seed=3)], "val": [_batch(B=60, F=8, seed=2)]}
    cfg = PolicyConfig(head="mdn", lstm_hidden=8, mlp_hidden=16)
    full, state = train_policy(
        cfg,
        data,
        NORM,
        0.2,
        tmp_path / "a",
        TrainConfig(epochs=4, batch_size=64, patience=10),
        progress=False,
        log_epochs=False,
    )
    losses = [h["train_loss"] for h in state["history"]]
    assert losses[-1] < losses[0]
    import shutil

    cfg4 = TrainConfig(epochs=4, batch_size=64, patience=10)
    train_policy(cfg, data, NORM, 0.2, tmp_path / "b", cfg4, progress=False, log_epochs=False)
    shutil.rmtree(tmp_path / "b" / "epoch-3")  # as if killed during the last epoch
    assert sorted(p.name for p in (tmp_path / "b").iterdir() if p.is_dir()) == ["epoch-2"]
    resumed, _ = train_policy(cfg, data, NORM, 0.2, tmp_path / "b", cfg4, resume=True, progress=False, log_epochs=False)
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k)
    with pytest.raises(ValueError, match="cannot resume"):  # checkpoints of another architecture
        train_policy(
            PolicyConfig(head="mdn", lstm_hidden=6, mlp_hidden=16),
            data,
            NORM,
            0.2,
            tmp_path / "b",
            cfg4,
            resume=True,
            progress=False,
            log_epochs=False,
        )
    # a fresh run in a used directory starts afresh: the same result, and only its own checkpoints are left
    again, state = train_policy(
        cfg,
        data,
        NORM,
        0.2,
        tmp_path / "b",
        TrainConfig(epochs=2, batch_size=64, patience=10),
        progress=False,
        log_epochs=False,
    )
    assert sorted(p.name for p in (tmp_path / "b").iterdir() if p.is_dir()) == ["epoch-0", "epoch-1"]
    assert len(state["history"]) == 2


def test_fine_tuning_starts_from_the_initial_weights_and_never_ends_worse(tmp_path):
    from tlprob.inference.train import FINE_TUNE_LR, TrainConfig, evaluate, train_policy

    data = {"train": [_batch(B=300, F=8, seed=1)], "val": [_batch(B=60, F=8, seed=2)]}
    shifted = {"train": [_batch(B=300, F=8, seed=4)], "val": [_batch(B=60, F=8, seed=5)]}
    cfg = PolicyConfig(head="mdn", lstm_hidden=8, mlp_hidden=16)
    quiet = {"progress": False, "log_epochs": False}
    base, _ = train_policy(cfg, data, NORM, 0.2, tmp_path / "a", TrainConfig(epochs=3, batch_size=64), **quiet)
    settings = TrainConfig.fine_tuning(tmp_path / "models", epochs=3, batch_size=64)
    assert settings.lr == FINE_TUNE_LR and settings.init == str(tmp_path / "models")
    tuned, state = train_policy(cfg, shifted, NORM, 0.2, tmp_path / "b", settings, init=base, **quiet)
    assert state["init_val"] == pytest.approx(evaluate(base, shifted["val"], 0.2))
    assert state["best_val"] <= state["init_val"]
    assert evaluate(tuned, shifted["val"], 0.2) == pytest.approx(state["best_val"])
    # a learning rate too small to move the loss: no epoch beats the start, and the start is returned unchanged
    frozen = TrainConfig.fine_tuning(tmp_path / "models", epochs=2, batch_size=64, lr=1e-12, lr_min=1e-12)
    kept, state = train_policy(cfg, shifted, NORM, 0.2, tmp_path / "c", frozen, init=base, **quiet)
    assert state["best_epoch"] == -1
    for (k, a), b in zip(base.state_dict().items(), kept.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)
    with pytest.raises(ValueError, match="another architecture"):
        train_policy(
            PolicyConfig(head="mdn", lstm_hidden=6, mlp_hidden=16),
            shifted,
            NORM,
            0.2,
            tmp_path / "d",
            settings,
            init=base,
            **quiet,
        )


def test_gaussian_mixture_matches_pyro_mixture_same_family():
    import pyro.distributions as dist

    from tlprob.policy.distributions import GaussianMixture

    g = torch.Generator().manual_seed(0)
    logits, loc, scale = (
        torch.randn(4, 3, generator=g),
        torch.randn(4, 3, generator=g),
        0.1 + torch.rand(4, 3, generator=g),
    )
    mine = GaussianMixture(logits, loc, scale)
    ref = dist.MixtureSameFamily(dist.Categorical(logits=logits), dist.Normal(loc, scale))
    x = torch.linspace(-3, 3, 7)[:, None].expand(7, 4)
    torch.testing.assert_close(mine.log_prob(x), ref.log_prob(x))
    torch.manual_seed(1)
    draws = mine.sample((40000,))
    torch.testing.assert_close(draws.mean(0), ref.mean, atol=0.02, rtol=0)
    torch.testing.assert_close(draws.var(0), ref.variance, atol=0.03, rtol=0.05)


def test_one_step_scores_are_the_per_step_training_losses(tracked_corpus):
    """The one-step table scores every step of a window (teacher forcing), one window origin per second,
    per scenario. (Whether the signal-aware MDNs beat the signal-blind ones at it is measured by
    ``benchmarks/bench_policy.py``, not asserted: on the family corpus they do not.)"""
    from tlprob.data.summary import default_windows
    from tlprob.data.windows import WindowSpec
    from tlprob.inference.data import teacher_batch
    from tlprob.inference.scoring import one_step_scores, one_step_table, scenario_windows
    from tlprob.policy import default_models_dir

    short, long = default_windows(tracked_corpus, WindowSpec(source="tracked"))  # what the models were trained on
    models = {name: load_policy(default_models_dir() / name)[0] for name in ("mdn_All", "mdn_NoTL", "det_All")}
    idx = np.flatnonzero((short.meta["split"] == "test").to_numpy())[:7]
    scores = one_step_scores(models["mdn_All"], short, idx)
    batch = teacher_batch(short, idx)
    steps = batch.actions.shape[1]
    np.testing.assert_allclose(
        scores["nll"],
        -sequence_log_likelihood(models["mdn_All"], batch, short.spec.grid.dt).detach().numpy() / steps,
        rtol=1e-5,
    )
    det = one_step_scores(models["det_All"], short, idx)
    assert det["nll"].isna().all()
    np.testing.assert_allclose(
        det["se"],
        sequence_squared_error(models["det_All"], batch, short.spec.grid.dt).detach().numpy() / steps,
        rtol=1e-5,
    )

    table = one_step_table(models, short, long)
    assert list(table.index) == ["G", "R", "GY", "YR", "RG", "GYR"]
    assert np.isfinite(table[[("nll", "mdn_All"), ("nll", "mdn_NoTL"), ("mse", "det_All")]].to_numpy()).all()
    every = np.flatnonzero(((short.meta["split"] == "test") & (short.meta["scenario"] == "YR")).to_numpy())
    assert table.loc["YR", ("n", "")] == pytest.approx(len(every) / 5, rel=0.05)  # one window origin per second
    picked = {scenario: idx for scenario, _, idx in scenario_windows(short, long, split=None)}  # every split
    all_yr = (short.meta["scenario"] == "YR").to_numpy()
    assert set(picked) == set(table.index) and len(picked["YR"]) == pytest.approx(all_yr.sum() / 5, rel=0.05)
    assert len(picked["YR"]) > table.loc["YR", ("n", "")]
    assert set(short.meta["scenario"].to_numpy()[picked["YR"]]) == {"YR"}
