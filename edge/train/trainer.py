"""Training one architecture on a built dataset: the paper's recipe, resumable.

Adam (eps 1e-7), MSE over all 16 outputs of each window (zero initial state per window;
`carry_state`: the state carried from window to window of a recording, truncated
backpropagation through time, in validation and test too), batch 20, at most 100 epochs,
early stop after `patience` epochs without a better validation loss. The run directory holds:
- `best.pt`: the best model so far, in the zoo's checkpoint format, with the facts export
  needs (`frame_spec`) and how it was trained (dataset, split, seed, losses);
- `last.pt`: everything needed to resume after an interruption (weights, optimizer, epoch,
  early-stop counters, random state), written atomically after every epoch;
- `history.json` (one row per epoch) and `tensorboard/` (the same curves).
"""

from __future__ import annotations

import json
import math
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from edge.camera import Intrinsics
from edge.data.build import DatasetError
from edge.data.loader import SequenceDataset, dataset_split, read_manifest
from edge.errors import EdgeError
from edge.models import build_model
from edge.models.checkpoint import save_checkpoint
from edge.models.config import FIDELITY_PRESETS, ModelConfig
from edge.preprocess import FrameSpec

RUN_FORMAT = "edge-training-run"


class TrainingError(EdgeError):
    """Training cannot start or continue; the message says why and what to do."""


# Where the authors' training differs from ours (`--fidelity authors`): their learning rate and
# seed are edge-train's defaults then; the training windows are taken in order every epoch, and
# the last epoch's model is the one tested (`final.pt`; ours: shuffled, the best on validation).
AUTHORS_TRAINING_DEFAULTS = {"learning_rate": 5e-4, "seed": 20250703}


@dataclass(frozen=True)
class TrainSettings:
    architecture: str = "early-lstm"
    learning_rate: float = 1e-3
    normalization: str = "none"
    padded: bool = False
    fidelity: str = "paper"  # edge.models.config.FIDELITY_PRESETS
    zacn_offsets: str = ""  # edge.models.config.ZACN_OFFSETS; empty: the fidelity preset's
    seed: int = 0
    split_seed: int = 0  # which recordings are train/val/test; the same for every model compared
    epochs: int = 100
    patience: int = 3
    batch_size: int = 20
    sequence: int = 16
    # Each batch row a lane of consecutive windows, the state carried (detached) from one into
    # the next, as on the car, where a drive is thousands of frames: a core trained only from
    # zero states may drift past its windows' length (edge.analysis state measures it).
    carry_state: bool = False
    # A checkpoint whose weights the run starts from (the same architecture and input), e.g. a
    # model trained from zero states, then taught with `carry_state` to hold its state.
    init_from: str = ""
    device: str = "auto"  # auto: cuda when available, else cpu
    max_train_windows: int | None = None  # a random subset per epoch (quick runs); None: all
    # Validation on a fixed, evenly spread subset of the validation windows (the same every
    # epoch, so epochs compare); None: all. The test always takes every test window.
    max_val_windows: int | None = None


@dataclass
class TrainResult:
    run_dir: Path
    best_checkpoint: Path
    epochs_run: int
    best_epoch: int
    best_val_loss: float
    test_loss: float | None
    stopped_early: bool
    tested_checkpoint: Path | None = None  # whose test_loss it is: best.pt, or final.pt (authors)


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise TrainingError(f"device {name!r}: no CUDA device is available here; use --device cpu")
    return torch.device(name)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _training_duty(manifest: dict) -> float | None:
    """The duty the training drives went at (the median of the recordings'; None when a
    recording does not say): the speed the model learnt to steer at, carried into its metadata
    for whatever drives it (`edge-run --sim` drives at it)."""
    duties = [recording.get("duty") for recording in manifest["recordings"]]
    return None if None in duties else round(float(np.median(duties)), 4)


def _steering_limits(manifest: dict) -> dict:
    """{"steering_limits_rad": …}: the steering range of the car(s) the recordings were driven
    with, when every recording says and they agree (export writes it into the model); else {}."""
    limits = {json.dumps(recording.get("steering_limits_rad")) for recording in manifest["recordings"]}
    if len(limits) != 1 or limits == {"null"}:
        return {}
    return {"steering_limits_rad": json.loads(limits.pop())}


def _dataset_facts(manifest: dict, dataset: Path) -> tuple[dict, Intrinsics | None]:
    """The one frame spec every recording shares (the model's input), and its intrinsics."""
    recordings = manifest["recordings"]
    if len(recordings) < 3:
        raise TrainingError(
            f"{dataset}: {len(recordings)} recording(s); a train/val/test split by recording needs at least 3"
        )
    specs = {json.dumps(r["frame_spec"], sort_keys=True) for r in recordings}
    if len(specs) != 1:
        raise TrainingError(
            f"{dataset}: recordings have different frame specs ({'; '.join(sorted(specs))}); "
            "build one dataset per camera setting"
        )
    intrinsics = recordings[0].get("intrinsics")
    return recordings[0]["frame_spec"], Intrinsics.from_dict(intrinsics) if intrinsics else None


def _carry(state, carried: list[list[bool]] | None, step: int, device):
    """The state a batch starts from: None (zero) unless the batches are lanes (`carried`);
    then the batch before's, detached (truncated backpropagation through time) and zeroed in
    the rows whose lane starts anew."""
    if carried is None or state is None:
        return None
    keep = torch.tensor(carried[step], dtype=torch.float32, device=device)[:, None]
    return tuple(part.detach() * keep for part in state)


def _loss(predicted, steering, weight=None):
    """MSE over every output; of a weighted dataset, over what each label weighs (HG-DAgger: a
    person's takeovers more, the model's own commands not at all)."""
    if weight is None:
        return torch.nn.functional.mse_loss(predicted, steering)
    return (weight * (predicted - steering) ** 2).sum() / weight.sum().clamp(min=1e-6)


def _evaluate(model, loader, device, carried: list[list[bool]] | None = None) -> float:
    """The MSE over the loader's windows, each from a zero state, or with `carried` (lanes of
    consecutive windows, `lane_batches`) from the state the window before left, as on the car."""
    model.eval()
    total, count, state = 0.0, 0, None
    with torch.no_grad():
        for step, (frames, steering, *weight) in enumerate(loader):
            predicted, state = model(frames.to(device), _carry(state, carried, step, device))
            if weight:  # a weighted dataset: the MSE over what its labels weigh
                total += float((weight[0].to(device) * (predicted - steering.to(device)) ** 2).sum())
                count += float(weight[0].sum())
                continue
            total += float(((predicted - steering.to(device)) ** 2).sum())
            count += steering.numel()
    model.train()
    return total / max(count, 1)


def _save_state(path: Path, payload: dict) -> None:
    partial = path.with_name(path.name + ".partial")
    torch.save(payload, partial)
    partial.replace(path)


def _model_config(settings: TrainSettings, frame_spec: dict, intrinsics: Intrinsics | None) -> ModelConfig:
    """The architecture at the dataset's model resolution, with the fidelity preset's options."""
    fidelity = dict(FIDELITY_PRESETS[settings.fidelity])
    if settings.zacn_offsets:
        fidelity["zacn_offsets"] = settings.zacn_offsets
    frame = FrameSpec.from_dict(frame_spec)
    return ModelConfig(
        settings.architecture,
        normalization=settings.normalization,
        padded=settings.padded,
        input_height=frame.model_height,
        input_width=frame.model_width,
        intrinsics=intrinsics,
        **fidelity,
    )


def _restore(last_path: Path, settings: TrainSettings, dataset: Path, model, optimizer) -> dict:
    """A run's saved state (model, optimizer, RNG, history) back into place; refused when the
    run was made with other settings (but `epochs` and `patience`) or other data."""
    saved = torch.load(last_path, map_location="cpu", weights_only=True)  # RNG state stays on the CPU
    if saved.get("format") != RUN_FORMAT:
        raise TrainingError(f"{last_path}: not a training state file")
    extendable = ("epochs", "patience")  # a finished run may be continued for longer
    # A setting added since the run was saved had its default value then.
    same = {k: v for k, v in {**asdict(TrainSettings()), **saved["settings"]}.items() if k not in extendable}
    if same != {k: v for k, v in asdict(settings).items() if k not in extendable} or saved["dataset"] != str(
        dataset
    ):
        raise TrainingError(
            f"{last_path.parent}: was trained with other settings or data "
            f"({saved['settings']} on {saved['dataset']}); resume with the same ones"
        )
    model.load_state_dict(saved["model"])
    optimizer.load_state_dict(saved["optimizer"])
    torch.set_rng_state(saved["torch_rng"])
    return json.loads(saved["state"])


def lanes(follows: list[bool], starts: list[int], steps: int) -> tuple[list[int], list[list[bool]]]:
    """Lanes of consecutive windows, one from each of `starts`, `steps` windows long. Returns
    the windows in batch order (step by step, a window per lane) and, per step, which lanes
    carry their state on (False: it starts from zero — at the first step and where a lane
    passes into another recording)."""
    order, carried = [], []
    for step in range(steps):
        windows = [(start + step) % len(follows) for start in starts]
        order.extend(windows)
        carried.append([step > 0 and follows[window] for window in windows])
    return order, carried


def lane_batches(windows, starts: list[int], steps: int, device) -> tuple[torch.utils.data.DataLoader, list]:
    """A loader of `lanes` over a SequenceDataset (a batch per step) and the lanes' `carried`."""
    windows.set_offset(0)  # windows end to end: a shard's 256 frames are 16 of them
    order, carried = lanes(windows.follows(), starts, steps)
    subset = torch.utils.data.Subset(windows, order)
    return torch.utils.data.DataLoader(
        subset, batch_size=len(starts), pin_memory=device.type == "cuda"
    ), carried


def _evaluation_lanes(windows, settings: TrainSettings, device, limit: int | None = None):
    """Validation or test with the state carried: `batch_size` lanes, each over its own
    stretch of the windows in order (all of them, or about `limit`), spread evenly."""
    count = max(1, min(settings.batch_size, len(windows)))
    stretch = len(windows) // count
    steps = min(stretch, max(1, (limit or len(windows)) // count))
    return lane_batches(windows, [lane * stretch for lane in range(count)], steps, device)


def _train_epoch(
    model, optimizer, train_set, settings: TrainSettings, epoch: int, device, progress: bool
) -> float:
    """One epoch over the training windows (a seeded subset and offset per epoch; in order
    under the authors' fidelity, as their loader; with `carry_state`, lanes from random
    windows on); returns the mean training loss."""
    generator = torch.Generator().manual_seed(settings.seed * 1000 + epoch)
    pin = device.type == "cuda"
    carried = None
    if settings.carry_state:
        steps = max(1, (settings.max_train_windows or len(train_set)) // settings.batch_size)
        starts = torch.randint(len(train_set), (settings.batch_size,), generator=generator).tolist()
        loader, carried = lane_batches(train_set, starts, steps, device)
    else:
        train_set.set_offset(int(torch.randint(settings.sequence, (1,), generator=generator)))
        order = torch.randperm(len(train_set), generator=generator)
        if settings.max_train_windows:
            order = order[: settings.max_train_windows]
        if settings.fidelity == "authors":  # their loader: not shuffled
            order = order.sort().values
        subset = torch.utils.data.Subset(train_set, order.tolist())
        loader = torch.utils.data.DataLoader(subset, batch_size=settings.batch_size, pin_memory=pin)
    total, count, state = 0.0, 0, None
    bar = tqdm(loader, desc=f"epoch {epoch}", unit="batch", leave=False, disable=not progress)
    for step, (frames, steering, *weight) in enumerate(bar):
        predicted, state = model(frames.to(device, non_blocking=pin), _carry(state, carried, step, device))
        loss = _loss(
            predicted, steering.to(device, non_blocking=pin), weight[0].to(device) if weight else None
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        total, count = total + loss.item() * len(steering), count + len(steering)
        bar.set_postfix(loss=f"{total / count:.2e}")
    return total / max(count, 1)


def _test(model, test_set, run_dir: Path, settings: TrainSettings, facts: dict, state: dict, device):
    """The test loss of the model the protocol tests: the best on validation (ours, written
    into best.pt), or the last epoch's (the authors', written as final.pt). Returns (loss,
    checkpoint); (None, best.pt) without test windows."""
    from edge.models.checkpoint import load_checkpoint

    best_path = run_dir / "best.pt"
    if not len(test_set):
        return None, best_path
    test_loader, carried = torch.utils.data.DataLoader(test_set, batch_size=settings.batch_size), None
    if settings.carry_state:  # tested as validated, the state carried
        test_loader, carried = _evaluation_lanes(test_set, settings, device)
    if settings.fidelity == "authors":  # the last epoch's model, as their code tests it
        tested = run_dir / "final.pt"
        test_loss = _evaluate(model, test_loader, device, carried)
        last = state["history"][-1] if state["history"] else {}
        losses = {key: last[key] for key in ("train_loss", "val_loss") if key in last}
        save_checkpoint(tested, model, {**facts, "epoch": state["epoch"], **losses, "test_loss": test_loss})
        return test_loss, tested
    best = load_checkpoint(best_path)
    test_loss = _evaluate(best.model.to(device), test_loader, device, carried)
    save_checkpoint(best_path, best.model, {**best.facts, "test_loss": test_loss})
    return test_loss, best_path


def _fit(model, optimizer, data, settings: TrainSettings, state: dict, facts: dict, run_dir: Path, progress):
    """Epochs until `settings.epochs` or early stopping: after each, the best model so far in
    best.pt (with `facts`), the whole state in last.pt (a run resumes from it), history.json and
    tensorboard's curves. `state` is updated in place."""
    from torch.utils.tensorboard import SummaryWriter

    (train_set, (val_loader, val_carried)), device = data, next(model.parameters()).device
    writer = SummaryWriter(str(run_dir / "tensorboard"))
    try:
        while state["epoch"] < settings.epochs and state["bad_epochs"] < settings.patience:
            epoch, started = state["epoch"] + 1, time.perf_counter()
            train_loss = _train_epoch(model, optimizer, train_set, settings, epoch, device, progress)
            val_loss = _evaluate(model, val_loader, device, val_carried)
            improved = val_loss < state["best_val_loss"]
            if improved:
                state.update(best_val_loss=val_loss, best_epoch=epoch, bad_epochs=0)
                losses = {"val_loss": val_loss, "train_loss": train_loss}
                save_checkpoint(run_dir / "best.pt", model, {**facts, "epoch": epoch, **losses})
            else:
                state["bad_epochs"] += 1
            seconds = time.perf_counter() - started
            state["history"].append(
                {
                    "epoch": epoch,
                    "train_loss": train_loss,
                    "val_loss": val_loss,
                    "seconds": seconds,
                    "best": improved,
                }
            )
            state["epoch"] = epoch
            writer.add_scalar("loss/train", train_loss, epoch)
            writer.add_scalar("loss/val", val_loss, epoch)
            writer.flush()
            saved = {"format": RUN_FORMAT, "settings": asdict(settings), "dataset": facts["dataset"]}
            saved.update(model=model.state_dict(), optimizer=optimizer.state_dict(), state=json.dumps(state))
            _save_state(run_dir / "last.pt", {**saved, "torch_rng": torch.get_rng_state()})
            (run_dir / "history.json").write_text(json.dumps(state["history"], indent=2))
            if progress:
                best = "  (best)" if improved else ""
                print(
                    f"epoch {epoch}: train {train_loss:.3e}  val {val_loss:.3e}{best}  {seconds:.0f} s",
                    flush=True,
                )
    finally:
        writer.close()


def _open_run_dir(run_dir: Path, resume: bool) -> None:
    if run_dir.exists() and any(run_dir.iterdir()) and not resume:
        raise TrainingError(
            f"{run_dir}: already holds a run; pass --resume to continue it or choose another --out"
        )
    if resume and not (run_dir / "last.pt").exists():
        raise TrainingError(f"{run_dir}: nothing to resume (no last.pt); start without --resume")
    run_dir.mkdir(parents=True, exist_ok=True)


def _model_to_train(config, settings: TrainSettings, device) -> torch.nn.Module:
    try:
        model = build_model(config).to(device)
    except ValueError as error:
        raise TrainingError(
            f"{settings.architecture} on {config.input_width}×{config.input_height} frames: {error}; "
            "train with --padded or build the dataset with a smaller --downscale"
        ) from None
    if settings.init_from:
        from edge.models.checkpoint import CheckpointError, load_checkpoint

        try:
            start = load_checkpoint(settings.init_from)
        except CheckpointError as error:
            raise TrainingError(f"--init-from: {error}") from None
        if start.model.config != config:
            raise TrainingError(
                f"--init-from {settings.init_from}: its model ({start.model.config.architecture}, "
                f"{start.model.config.input_width}×{start.model.config.input_height}) is not the one "
                f"this run trains ({config.architecture}, {config.input_width}×{config.input_height}, "
                "with these options); start from a checkpoint of the same architecture and dataset"
            )
        model.load_state_dict(start.model.state_dict())
    # NHWC convolutions: faster training on CPU (oneDNN; edge.models.extractors), same results.
    return model.to(memory_format=torch.channels_last)


def _validation_loader(val_set, settings: TrainSettings, device) -> torch.utils.data.DataLoader:
    """Every validation window, or `max_val_windows` of them evenly spread (the same each epoch)."""
    if settings.max_val_windows and len(val_set) > settings.max_val_windows:
        spread = np.linspace(0, len(val_set) - 1, settings.max_val_windows).round().astype(int)
        val_set = torch.utils.data.Subset(val_set, sorted(set(spread.tolist())))
    pin = device.type == "cuda"
    return torch.utils.data.DataLoader(val_set, batch_size=settings.batch_size, pin_memory=pin)


def train(
    dataset: str | Path,
    run_dir: str | Path,
    settings: TrainSettings,
    resume: bool = False,
    progress: bool = True,
) -> TrainResult:
    """Trains (or resumes) one run in `run_dir`; returns where the best checkpoint is and its
    losses. Raises TrainingError for unusable data or run directories."""
    dataset, run_dir = Path(dataset), Path(run_dir)
    try:
        manifest = read_manifest(dataset)
    except DatasetError as error:
        raise TrainingError(str(error)) from None
    frame_spec, intrinsics = _dataset_facts(manifest, dataset)
    config = _model_config(settings, frame_spec, intrinsics)
    split = dataset_split(manifest, settings.split_seed)
    device = _device(settings.device)
    last_path, best_path = run_dir / "last.pt", run_dir / "best.pt"
    _open_run_dir(run_dir, resume)
    _seed_everything(settings.seed)
    model = _model_to_train(config, settings, device)
    optimizer = torch.optim.Adam(model.parameters(), lr=settings.learning_rate, eps=1e-7)
    state = {"epoch": 0, "best_val_loss": math.inf, "best_epoch": 0, "bad_epochs": 0, "history": []}
    if resume:
        state = _restore(last_path, settings, dataset, model, optimizer)

    train_set, val_set, test_set = (
        SequenceDataset(dataset, split[part], settings.sequence, with_depth=config.uses_depth)
        for part in ("train", "val", "test")
    )
    for name, part in (("training", train_set), ("validation", val_set)):
        if len(part) == 0:
            raise TrainingError(f"{dataset}: no {settings.sequence}-frame window in the {name} recordings")
    validation = (_validation_loader(val_set, settings, device), None)
    if settings.carry_state:  # validated as trained and driven, the state carried
        validation = _evaluation_lanes(val_set, settings, device, settings.max_val_windows)

    facts = {
        "frame_spec": frame_spec,
        "dataset": str(dataset),
        "duty": _training_duty(manifest),
        **_steering_limits(manifest),
        "split": split,
        "training": asdict(settings),
        "device": str(device),
    }
    _fit(model, optimizer, (train_set, validation), settings, state, facts, run_dir, progress)
    test_loss, tested = _test(model, test_set, run_dir, settings, facts, state, device)
    return TrainResult(
        run_dir,
        best_path,
        state["epoch"],
        state["best_epoch"],
        state["best_val_loss"],
        test_loss,
        state["bad_epochs"] >= settings.patience,
        tested,
    )
