"""Behaviour cloning of the policies (the paper's eq. 4 and 5), with checkpoints and resume.

MDN policies maximise the log-likelihood of the observed actions under the generative model
(:func:`tlprob.inference.model.sequence_log_likelihood`, equal to the Pyro model's, see the tests);
deterministic policies minimise the squared error of the most probable action. Adam, gradient
clipping, early stopping on the validation loss.

The loss of the steps where the policy's context shows a yellow light, or a red one under 5 s old,
is weighted by ``TrainConfig.signal_weight`` (default :data:`SIGNAL_WEIGHT` per head). The weight is
a function of the policy's inputs, so it changes where the fit spends its effort, not what the loss
is minimised by. What it does to the scores: ``docs/results/policy-seeds.md``.

Each epoch ends with a checkpoint directory written under a temporary name and renamed into place,
so a killed run leaves only complete checkpoints; :func:`train_policy` with ``resume=True`` starts
from the newest one. Every epoch's data order comes from ``(seed, epoch)``, so a resumed run
continues exactly as the uninterrupted one would have. A checkpoint records the architecture and the
training settings, and resuming with any other (:func:`resume_conflicts`) is refused: the learning
rate's schedule follows ``epochs``, so even more epochs would give a model that no uninterrupted run
gives, and its model file would record settings it was not trained with.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from tlprob.data.io import atomic_write
from tlprob.distributed import Runner
from tlprob.errors import DataError
from tlprob.inference.model import TeacherBatch, step_log_likelihood, step_squared_error
from tlprob.policy.features import Normaliser
from tlprob.policy.modelfile import load_policy, save_policy
from tlprob.policy.networks import INTENT_GO, INTENT_STOP, PolicyConfig, PolicyNet

#: Default ``TrainConfig.signal_weight`` per head. The MSE-trained f_d gains from it: its yellow-light
#: mistakes were bias, not noise (docs/results/policy-seeds.md); the MDN beat the non-TL variants without it.
SIGNAL_WEIGHT = {"det": 6.0, "mdn": 1.0}

#: Adam's first learning rate when fine-tuning (:meth:`TrainConfig.fine_tuning`), and its patience in epochs.
FINE_TUNE_LR = 3e-4
FINE_TUNE_PATIENCE = 2


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings.

    Attributes:
        epochs: at most this many passes over the training sequences.
        batch_size: sequences per gradient step for the longest set; shorter sets take as many more
            sequences as keeps the actions per step the same.
        lr: Adam learning rate at the first epoch; it decays along a cosine to ``lr_min`` at the last.
        lr_min: learning rate of the last epoch.
        patience: stop after this many epochs without a better validation loss.
        grad_clip: global gradient-norm clip.
        seed: seed of the initialisation and of every epoch's data order.
        max_train: use at most this many training sequences (a seeded subset; None: all).
        init: fine-tune: the models directory whose policies (same names) the training starts from, with
            their normalisers; None: a random initialisation and a normaliser fitted on the corpus.
            :meth:`fine_tuning` gives the learning rates suited to it.
        signal_weight: weight of the loss at the steps where the policy's context shows a yellow light,
            or a red one that began less than 5 s ago (:meth:`Normaliser.signal_change`); 1 elsewhere.
            None: ``SIGNAL_WEIGHT`` of the head. The weight is a function of the policy's own inputs, so
            the loss's minimiser is unchanged (the conditional mean action for f_d, the conditional
            density for f_p); it moves the fit's effort to those rare steps (about 5 % of the training
            steps). Variants without the TL block cannot see the signal and train unweighted.
    """

    epochs: int = 10
    batch_size: int = 256
    lr: float = 3e-3
    lr_min: float = 1e-4
    patience: int = 3
    grad_clip: float = 5.0
    seed: int = 0
    max_train: int | None = None
    signal_weight: float | None = None
    init: str | None = None

    @classmethod
    def fine_tuning(cls, init: str | os.PathLike, **fields) -> TrainConfig:
        """Settings that fine-tune the policies of models directory ``init``: Adam from ``FINE_TUNE_LR``
        (a tenth of a fresh run's) decaying to a tenth of it, stopping after ``FINE_TUNE_PATIENCE``
        epochs without a better validation loss; ``fields`` set the rest."""
        fields = {"lr": FINE_TUNE_LR, "lr_min": FINE_TUNE_LR / 10, "patience": FINE_TUNE_PATIENCE} | fields
        return cls(init=str(init), **fields)

    def __post_init__(self) -> None:
        if self.signal_weight is not None and not self.signal_weight > 0:
            raise ValueError(
                f"The 'signal_weight' parameter of TrainConfig must be > 0. Got {self.signal_weight!r} instead."
            )

    def for_head(self, head: str) -> TrainConfig:
        """These settings with ``signal_weight`` resolved for a ``head`` (``SIGNAL_WEIGHT`` where None)."""
        return self if self.signal_weight is not None else replace(self, signal_weight=SIGNAL_WEIGHT[head])

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields."""
        return asdict(self)


def loss_sum(
    net: PolicyNet, batch: TeacherBatch, dt: float, signal_weight: float = 1.0, go_weight: float = 1.0
) -> torch.Tensor:
    """Sum over sequences and steps: NLL of the actions (MDN, nats; eq. 5) or squared error (MLP; eq. 4),
    each step weighted by ``signal_weight`` where :meth:`Normaliser.signal_change` marks it, by 1 elsewhere,
    and each sequence of a driver who went (intent :data:`~tlprob.policy.networks.INTENT_GO`) by
    ``go_weight``. A weight that depends only on the policy's inputs (the context, the intent) leaves the
    conditional density of the action given them the loss's minimiser."""
    if net.config.head == "mdn":
        log_p, ctx = step_log_likelihood(net, batch, dt)
        per_step = -log_p
    else:
        per_step, ctx = step_squared_error(net, batch, dt)
    if signal_weight != 1.0:
        per_step = per_step * (1 + (signal_weight - 1) * net.normaliser.signal_change(net.config.variant, ctx))
    per_sequence = per_step.sum(-1)
    if go_weight != 1.0:
        per_sequence = per_sequence * torch.where(batch.intent == INTENT_GO, go_weight, 1.0)
    return per_sequence.sum()  # sequences first: the same sum as the sequence objectives


@torch.no_grad()
def evaluate(
    net: PolicyNet,
    batches: list[TeacherBatch],
    dt: float,
    chunk: int = 2048,
    signal_weight: float = 1.0,
    go_weight: float = 1.0,
) -> float:
    """Loss per action over every step of every sequence of ``batches`` (weighted as :func:`loss_sum`)."""
    net.eval()
    total, steps = 0.0, 0
    for batch in batches:
        for lo in range(0, len(batch.actions), chunk):
            part = batch.index(slice(lo, lo + chunk))
            total += float(loss_sum(net, part, dt, signal_weight, go_weight))
            steps += part.actions.numel()
    return total / steps


def _decision_sets(data: dict[str, list[TeacherBatch]], split: str, config: PolicyConfig) -> list[TeacherBatch]:
    """The decision sequences of ``split`` (:class:`~tlprob.inference.data.SequenceSpec`) where the policy
    reads the intent; none for the others."""
    from tlprob.inference.data import DECISIONS

    return list(data.get(f"{split}{DECISIONS}", [])) if config.intent else []


#: Largest weight :func:`_go_weight` gives a sequence of a driver who went.
MAX_GO_WEIGHT = 10.0


def _go_weight(sets: list[TeacherBatch]) -> float:
    """The weight that makes the training sequences of drivers who went weigh as much as those of drivers
    who stopped (at most ``MAX_GO_WEIGHT``): at a yellow light most drivers the policy is told about stop."""
    stops = sum(int((t.intent == INTENT_STOP).sum()) for t in sets)
    goes = sum(int((t.intent == INTENT_GO).sum()) for t in sets)
    return float(min(max(stops / goes, 1.0), MAX_GO_WEIGHT)) if goes else 1.0


def _checkpoints(directory: Path) -> list[Path]:
    return sorted((p for p in directory.glob("epoch-*") if p.is_dir()), key=lambda p: int(p.name.split("-")[1]))


def _save_checkpoint(directory: Path, epoch: int, net: PolicyNet, opt: torch.optim.Optimizer, state: dict) -> None:
    tmp = directory / f".epoch-{epoch}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    tensors = {f"model.{k}": v.detach().contiguous() for k, v in net.state_dict().items()}
    opt_state = opt.state_dict()
    for i, s in opt_state["state"].items():
        for k, v in s.items():
            if torch.is_tensor(v):
                tensors[f"opt.{i}.{k}"] = v.detach().contiguous()
    save_file(tensors, tmp / "state.safetensors")
    (tmp / "state.json").write_text(json.dumps(state | {"epoch": epoch, "param_groups": opt_state["param_groups"]}))
    os.replace(tmp, directory / f"epoch-{epoch}")  # atomic: a checkpoint exists whole or not at all
    for old in _checkpoints(directory)[:-2]:
        shutil.rmtree(old, ignore_errors=True)


def _resume_conflict(work: Path, config: PolicyConfig, train: TrainConfig) -> str | None:
    """Why the newest checkpoint in ``work`` cannot be resumed as ``config`` trained with ``train`` (resolved
    for its head): the settings that differ, old and new; None where they agree or there is no checkpoint."""
    if not _checkpoints(work):
        return None
    latest = _checkpoints(work)[-1]
    saved = json.loads((latest / "state.json").read_text())
    now = {**config.to_dict(), **train.to_dict()}
    was = {key: "unrecorded" for key in now} | saved.get("config", {}) | saved.get("train", {})
    differ = [key for key in now if was[key] != now[key]]
    if not differ:
        return None
    return (
        f"cannot resume {config.name} from {latest}: it was trained with "
        f"{', '.join(f'{k}={was[k]}' for k in differ)}, not {', '.join(f'{k}={now[k]}' for k in differ)}; "
        "resume with those settings, or train without --resume to start afresh"
    )


def resume_conflicts(work_dir: str | os.PathLike, configs: list[PolicyConfig], train: TrainConfig) -> list[str]:
    """What stops :func:`train_all` from resuming ``configs`` with ``train`` from the checkpoints in ``work_dir``:
    one message per model whose newest checkpoint was made with another architecture or other training
    settings (naming them); empty where every model can resume or starts afresh."""
    conflicts = (_resume_conflict(Path(work_dir) / c.name, c, train.for_head(c.head)) for c in configs)
    return [c for c in conflicts if c is not None]


def _load_checkpoint(path: Path, net: PolicyNet, opt: torch.optim.Optimizer) -> dict:
    tensors = load_file(path / "state.safetensors")
    state = json.loads((path / "state.json").read_text())
    net.load_state_dict({k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")})
    opt_state = {"state": {}, "param_groups": state["param_groups"]}
    for key, v in tensors.items():
        if key.startswith("opt."):
            _, i, name = key.split(".", 2)
            opt_state["state"].setdefault(int(i), {})[name] = v
    opt.load_state_dict(opt_state)
    return state


def train_policy(
    config: PolicyConfig,
    data: dict[str, list[TeacherBatch]],
    normaliser: Normaliser,
    dt: float,
    work_dir: str | os.PathLike,
    train: TrainConfig = TrainConfig(),
    resume: bool = False,
    progress: bool = True,
    log_epochs: bool = True,
    init: PolicyNet | None = None,
) -> tuple[PolicyNet, dict]:
    """Train one policy; returns the best network (by validation loss) and the training history.

    Args:
        data: ``train`` and ``val`` teacher-forcing sequences (a list of sets of different lengths), and for
            a policy with the intent input ``train_decisions`` and ``val_decisions`` too.
        work_dir: where the checkpoints of this model go.
        resume: continue from the newest checkpoint in ``work_dir`` if there is one; ValueError if it was made
            with another architecture or other settings (:func:`resume_conflicts`).
        progress: show a progress bar over the batches of each epoch.
        log_epochs: print one line per epoch (losses, and ``*`` for a new best).
        init: start from this network's weights (fine-tuning; its architecture must be ``config`` and its
            normaliser ``normaliser``). Its validation loss is the one to beat: where no epoch beats it,
            the result is ``init`` unchanged. The state records it as ``init_val``.

    The losses in the history, and the validation loss that picks the best epoch, are weighted by
    ``train.signal_weight`` as the training loss is.
    """
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    if not resume:  # a fresh run: checkpoints of an earlier one would be resumed from, or outlive the new ones
        for old in [*work.glob("epoch-*"), *work.glob(".epoch-*.tmp")]:
            shutil.rmtree(old)
        for old in (work / "best.safetensors", *work.glob(".best.safetensors.*.tmp")):
            old.unlink(missing_ok=True)
    train = train.for_head(config.head)
    torch.manual_seed(train.seed)
    net = PolicyNet(config, normaliser)
    if init is not None:
        if init.config != config or init.normaliser != normaliser:
            raise ValueError(f"cannot fine-tune {config.name} from a network of another architecture or normaliser")
        net.load_state_dict(init.state_dict())
    opt = torch.optim.Adam(net.parameters(), lr=train.lr)
    trainsets, valsets = (list(data[split]) + _decision_sets(data, split, config) for split in ("train", "val"))
    go_weight = _go_weight(trainsets) if config.intent else 1.0
    if train.max_train is not None:
        rng = np.random.default_rng(train.seed)
        trainsets = [
            t.index(
                torch.as_tensor(
                    np.sort(rng.choice(len(t.actions), min(train.max_train, len(t.actions)), replace=False))
                )
            )
            for t in trainsets
        ]
    # every batch's loss is its sum over actions divided by one constant, so the gradient is that of
    # the likelihood of all training sequences (long and short sets weighted by their actions)
    scale = float(train.batch_size * max(t.actions.shape[1] for t in trainsets))  # actions in a full batch
    state = {
        "history": [],
        "best_val": math.inf,
        "best_epoch": -1,
        "stale": 0,
        "best_state": None,
        "config": config.to_dict(),
        "train": train.to_dict(),
        "go_weight": go_weight,
    }
    start = 0
    if resume and _checkpoints(work):
        if conflict := _resume_conflict(work, config, train):
            raise ValueError(conflict)
        latest = _checkpoints(work)[-1]
        state = _load_checkpoint(latest, net, opt)
        start = state["epoch"] + 1
        if log_epochs:
            tqdm.write(f"{config.name}: resuming after epoch {start} ({latest})")
    best_tensors = load_file(work / "best.safetensors") if (resume and (work / "best.safetensors").is_file()) else None
    if init is not None and start == 0:  # the initial weights are the ones to beat
        state["init_val"] = state["best_val"] = evaluate(
            net, valsets, dt, signal_weight=train.signal_weight, go_weight=go_weight
        )
        best_tensors = {k: v.detach().clone().contiguous() for k, v in net.state_dict().items()}
        atomic_write(work / "best.safetensors", lambda tmp: save_file(best_tensors, tmp))
        if log_epochs:
            tqdm.write(f"{config.name}: initial val {state['init_val']:.4f}")
    for epoch in range(start, train.epochs):
        if state["stale"] >= train.patience:
            break
        net.train()
        for group in opt.param_groups:  # a cosine schedule, a function of the epoch alone (resume-safe)
            group["lr"] = train.lr_min + 0.5 * (train.lr - train.lr_min) * (
                1 + math.cos(math.pi * epoch / max(train.epochs - 1, 1))
            )
        rng = np.random.default_rng([train.seed, epoch])
        plan = []
        longest = max(t.actions.shape[1] for t in trainsets)
        for s, t in enumerate(trainsets):
            order = rng.permutation(len(t.actions))
            size = train.batch_size * longest // t.actions.shape[1]
            plan += [(s, order[lo : lo + size]) for lo in range(0, len(order), size)]
        plan = [plan[i] for i in rng.permutation(len(plan))]
        started = time.perf_counter()
        losses = []
        bar = tqdm(
            plan,
            desc=f"{config.name} epoch {epoch + 1}/{train.epochs}",
            unit="batch",
            disable=not progress,
            leave=False,
        )
        for s, idx in bar:
            batch = trainsets[s].index(torch.as_tensor(idx))
            loss = loss_sum(net, batch, dt, train.signal_weight, go_weight) / scale
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), train.grad_clip)
            opt.step()
            losses.append(loss.item() * scale / batch.actions.numel())
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
        bar.close()
        val = evaluate(net, valsets, dt, signal_weight=train.signal_weight, go_weight=go_weight)
        state["history"].append(
            {
                "epoch": epoch,
                "train_loss": float(np.mean(losses)),
                "val_loss": val,
                "seconds": time.perf_counter() - started,
            }
        )
        if val < state["best_val"] - 1e-5:
            state.update(best_val=val, best_epoch=epoch, stale=0)
            best_tensors = {k: v.detach().clone().contiguous() for k, v in net.state_dict().items()}
            atomic_write(work / "best.safetensors", lambda tmp: save_file(best_tensors, tmp))
        else:
            state["stale"] += 1
        _save_checkpoint(work, epoch, net, opt, state)
        if log_epochs:
            tqdm.write(
                f"{config.name}: epoch {epoch + 1} train {np.mean(losses):.4f} val {val:.4f}"
                f"{' *' if state['best_epoch'] == epoch else ''}"
            )
    if best_tensors is not None:
        net.load_state_dict(best_tensors)
    net.eval()
    return net, state


# ----------------------------------------------------------------------------- all eight models
def _save_sequences(path: Path, data: dict[str, list[TeacherBatch]]) -> None:
    tensors = {
        f"{split}.{i}.{f}": getattr(b, f).contiguous()
        for split, sets in data.items()
        for i, b in enumerate(sets)
        for f in TeacherBatch.__dataclass_fields__
    }
    atomic_write(path, lambda tmp: save_file(tensors, tmp))


def _load_sequences(path: Path) -> dict[str, list[TeacherBatch]]:
    tensors = load_file(path)
    keys = sorted({tuple(k.split(".")[:2]) for k in tensors})
    out: dict[str, list[TeacherBatch]] = {}
    for split, i in sorted(keys, key=lambda k: (k[0], int(k[1]))):
        out.setdefault(split, []).append(
            TeacherBatch(**{f: tensors[f"{split}.{i}.{f}"] for f in TeacherBatch.__dataclass_fields__})
        )
    return out


def _initial_policy(config: PolicyConfig, train: TrainConfig, dt: float) -> tuple[PolicyNet | None, dict | None]:
    """The policy ``config`` fine-tunes from (``train.init``) and what the model file records of it:
    its directory, weights' hash and training fingerprint; ``(None, None)`` for a fresh run. Raises
    :class:`tlprob.DataError` where ``train.init`` has no such policy or one of another architecture or step."""
    if train.init is None:
        return None, None
    stem = Path(train.init) / config.name
    if not stem.with_suffix(".json").is_file():
        raise DataError("bad_model_file", f"no policy {config.name} to fine-tune from", source=str(train.init))
    net, meta = load_policy(stem)
    if net.config != config:
        raise DataError(
            "bad_model_file", f"its architecture {net.config.to_dict()} is not {config.to_dict()}", source=str(stem)
        )
    if not math.isclose(meta["dt"], dt):
        raise DataError("bad_model_file", f"its step is {meta['dt']} s, the corpus's {dt} s", source=str(stem))
    origin = {
        "models": str(Path(train.init).resolve()),
        "weights_sha256": meta["weights_sha256"],
        "training_fingerprint": meta.get("training_fingerprint"),
    }
    return net, origin


def _train_job(args) -> dict:
    config, work, out, dt, fp, train, resume = args
    train = train.for_head(config.head)
    torch.set_num_threads(1)
    data = _load_sequences(Path(work) / "sequences.safetensors")
    init, origin = _initial_policy(config, train, dt)
    if init is None:
        normaliser = Normaliser(**json.loads((Path(work) / "normaliser.json").read_text()))
    else:
        normaliser = init.normaliser
    started = time.perf_counter()
    net, state = train_policy(
        config, data, normaliser, dt, Path(work) / config.name, train, resume=resume, progress=False, init=init
    )
    seconds = time.perf_counter() - started
    metrics = {
        "best_val_loss": state["best_val"],
        "best_epoch": state["best_epoch"],
        "epochs_run": len(state["history"]),
        "history": state["history"],
        "train_seconds_this_run": seconds,
        "train": train.to_dict(),
        "go_weight": state.get("go_weight", 1.0),
    }
    if origin is not None:
        metrics["fine_tuned_from"] = origin | {"val_loss_before": state.get("init_val")}
    save_policy(net, Path(out) / config.name, dt, fp, metrics)
    return {
        "model": config.name,
        "seconds": seconds,
        "best_val_loss": state["best_val"],
        "best_epoch": state["best_epoch"],
        "epochs": len(state["history"]),
    }


def train_all(
    tracked,
    out_dir: str | os.PathLike,
    configs: list[PolicyConfig],
    work_dir: str | os.PathLike,
    train: TrainConfig = TrainConfig(),
    sequences=None,
    resume: bool = False,
    runner: Runner | None = None,
) -> list[dict]:
    """Train ``configs`` (e.g. all variants x heads) on a tracked corpus, one model per chunk of ``runner``
    (default: serially in this process, no progress bar).

    Sequences and the normaliser are prepared once and shared through ``work_dir`` (safetensors and
    JSON), which the runner's workers must see (a local cluster does); each model trains on one thread
    and is written to ``out_dir/<name>.{safetensors,json}``. With ``train.init`` each policy is fine-tuned
    from the one of its name there, with that policy's normaliser (its file records ``fine_tuned_from``).
    """
    from tlprob.inference.data import SequenceSpec, fingerprint, fit_normaliser, training_sequences

    spec = sequences or SequenceSpec()
    work, out = Path(work_dir), Path(out_dir)
    work.mkdir(parents=True, exist_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    fp = fingerprint(tracked, spec)
    stamp = work / "sequences.json"
    if not (resume and stamp.is_file() and json.loads(stamp.read_text()).get("fingerprint") == fp):
        data = training_sequences(tracked, spec)
        _save_sequences(work / "sequences.safetensors", data)
        normaliser = json.dumps(fit_normaliser(data["train"][0], spec.grid.dt).to_dict())
        atomic_write(work / "normaliser.json", lambda tmp: Path(tmp).write_text(normaliser))
        sizes = {k: [len(b.actions) for b in v] for k, v in data.items()}
        text = json.dumps({"fingerprint": fp, "spec": asdict(spec), "sizes": sizes}, default=str)
        atomic_write(stamp, lambda tmp: Path(tmp).write_text(text))
    for c in configs:  # refuse a missing or mismatched initial policy before any work is sent out
        _initial_policy(c, train, spec.grid.dt)
    jobs = [(c, str(work), str(out), spec.grid.dt, fp, train, resume) for c in configs]
    runner = runner or Runner(progress=False)
    return sorted(runner.map(_train_job, jobs, "training policies", unit="model"), key=lambda r: r["model"])


def fit_decision(
    tracked, out_dir: str | os.PathLike, every: float = 0.4, tracker=None, init: str | os.PathLike | None = None
) -> dict:
    """Fit the pass/stop decision model (:mod:`tlprob.policy.decision`) on the training split's yellow
    lights and write ``out_dir/decision.json``.

    With ``init`` (a models directory) the fit fine-tunes that directory's decision model (its weights
    are the prior, :meth:`StopDecisionModel.fit`); where the corpus has too few samples for any fit
    (fewer than 20, or one outcome only), it is copied unchanged and ``fitted_on["kept"]`` says why.

    Samples: each yellow-onset event of a training trip at onset and every ``every`` s while the light
    is yellow (:func:`tlprob.data.events.yellow_onset_events`), with the features of a causal request
    at that time (the tracker on the measurements up to it, as the forecaster sees them) where the
    decision model applies; labels: the event's outcome.

    Returns:
        What it was fitted on, and its Brier score at the validation split's yellow onsets.
    """
    from tlprob.config import DEFAULT_GRID as grid
    from tlprob.data.events import yellow_onset_events
    from tlprob.data.windows import assign_splits
    from tlprob.inference.data import SPLIT_SEED
    from tlprob.inference.request import requests_from_tracks
    from tlprob.policy.decision import StopDecisionModel, deciding, request_features
    from tlprob.tracking import TrackerParams

    tracker = tracker or TrackerParams()
    tracks = tracked.tracks
    events, _ = yellow_onset_events(tracked, every=every)
    split = events["trip_id"].map(assign_splits(tracks, seed=SPLIT_SEED)).to_numpy()
    start = events["trip_id"].map(tracks.groupby("trip_id")["time"].min()).to_numpy()
    keep = (events["t"].to_numpy() - start >= grid.history_s + 1e-6) & np.isin(split, ["train", "val"])
    events, split = events[keep], split[keep]
    request = requests_from_tracks(
        tracks, events["trip_id"].to_numpy(), events["t"].to_numpy(), grid, tracker, lookback=10.0
    )
    X = request_features(
        request.d_hist,
        request.v_hist,
        grid.dt,
        events["elapsed"].to_numpy(),
        (events["yellow"] - events["elapsed"]).to_numpy(),
    )
    use = deciding(np.ones(len(events), bool), request.d_hist[:, -1], request.v_hist[:, -1])
    stop = events["stop"].to_numpy()
    train = use & (split == "train")
    fitted_on = {
        "samples": int(train.sum()),
        "events": int((train & (events["elapsed"].to_numpy() == 0)).sum()),
        "stop_share": float(stop[train].mean()),
        "every_s": every,
    }
    prior = None if init is None else StopDecisionModel.load(init)
    if prior is not None:
        fitted_on["fine_tuned_from"] = str(Path(init).resolve())
    try:
        model = StopDecisionModel.fit(X[train], stop[train], fitted_on, prior=prior)
    except DataError as exc:
        if prior is None:
            raise
        fitted_on = prior.fitted_on | {"kept": exc.detail}
        model = replace(prior, fitted_on=fitted_on)
    val = use & (split == "val") & (events["elapsed"].to_numpy() == 0)
    if val.any():
        fitted_on["val_onset_events"] = int(val.sum())
        fitted_on["val_onset_brier"] = float(np.mean((model.predict(X[val]) - stop[val]) ** 2))
    model.save(out_dir)
    return fitted_on


def fit_ood(corpus, out_dir: str | os.PathLike, windows: int = 20_000, seed: int = 0, runner=None) -> dict:
    """Fit the out-of-distribution quantiles (:mod:`tlprob.policy.ood`) on the inputs at t0 of ``windows``
    training-split windows of ``corpus`` (a seeded sample; the histories tracked causally, as a forecast
    sees them, in chunks on ``runner``) and write ``out_dir/ood.json``. Returns what it was fitted on."""
    from tlprob.data.summary import default_windows
    from tlprob.inference.request import requests_in_chunks
    from tlprob.policy.ood import OODModel, features

    short, _ = default_windows(corpus)
    train = np.flatnonzero((short.meta["split"] == "train").to_numpy())
    idx = np.sort(np.random.default_rng(seed).choice(train, min(windows, len(train)), replace=False))
    meta = short.meta.iloc[idx]
    request = requests_in_chunks(
        corpus.tracks, meta["trip_id"].to_numpy(), meta["t0"].to_numpy(), short.spec.grid, runner=runner
    )
    H = short.history_steps
    signal = short.take(["tl_phase", "tl_elapsed"], idx)
    x = features(
        request.d_hist,
        request.v_hist,
        request.fv_present,
        request.fv_d_hist,
        request.fv_v_hist,
        signal["tl_phase"][:, H - 1],
        signal["tl_elapsed"][:, H - 1],
        request.tod,
    )
    model = OODModel.fit(x, {"windows": len(idx), "split": "train", "seed": seed})
    model.save(out_dir)
    return model.fitted_on
