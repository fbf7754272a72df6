"""Training the residual ``f_theta`` of the hybrid model on a backbone dataset.

Loss (paper): for every sample the sum over its ``m`` backbone points of the Euclidean distance
between predicted and measured point (metres), averaged over the minibatch.  Adam, minibatches
drawn with replacement from the training split; the validation split (``val_fraction``) is
evaluated every ``eval_every`` iterations, the best model on it is kept, and training stops early
after ``patience`` evaluations without improvement.

Output folder (``out_dir``), every file written atomically:

* ``checkpoint.pt`` -- the full training state every ``checkpoint_every`` iterations and on
  interruption (Ctrl-C): model, best model, optimizer, scheduler, the torch Generator state, the
  history; ``resume=True`` continues from it bit for bit.
* ``model.pt`` -- the best model (:class:`~cwbc.learn.hybrid.HybridModel` file), also written on
  interruption, so an interrupted run is usable.
* ``config.json`` -- the training and model configuration, the robot, the data digest and split.
* ``metrics.json`` -- validation mean / max backbone error of the nominal and the hybrid model
  (metres), training time, iterations; ``history.csv``; ``learning_curve.png``.

Randomness: one ``numpy.random.SeedSequence(seed)`` spawns the split and the torch Generator
(parameter initialisation and minibatches); nothing is seeded globally.
"""

from __future__ import annotations

import copy
import csv
import io
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, TypedDict

import numpy as np
import torch

from .._checks import bounded, check_keys, choice, validate_fields
from ..experiment import ProgressCallback, provenance
from ..io import write_bytes_atomic, write_json_atomic, write_text_atomic
from ..model.kinematics import backbone as kin_backbone
from ..plotting import new_figure, save_png
from .anode import HybridBackbone, HybridConfig
from .dataset import BackboneDataset, check_same_robot
from .hybrid import HybridModel
from .threads import torch_threads

log = logging.getLogger(__name__)

__all__ = [
    "TrainConfig",
    "TrainResult",
    "quick_config",
    "train_residual",
    "backbone_errors",
    "evaluate_model",
    "CHECKPOINT_FORMAT",
]

CHECKPOINT_FORMAT = "cwbc-hybrid-checkpoint/1"
LR_SCHEDULES = ("cosine", "constant")


class HistoryRecord(TypedDict):
    """One validation of the training history (metres, seconds); the training losses are None for
    the untrained model at iteration 0."""

    iteration: int
    train_loss_m: float | None
    train_mean_m: float | None
    val_mean_m: float
    lr: float
    elapsed_s: float


@dataclass(frozen=True)
class TrainConfig:
    """Training hyperparameters (paper defaults where it gives them).

    iterations : int          Adam steps (paper: 20000).
    batch_size : int          minibatch size (paper: 256).
    lr : float                Adam learning rate (paper: 1e-3).
    lr_schedule : str         "constant" (paper) or "cosine" (decay to ``lr_min`` over ``iterations``).
    lr_min : float            end of the cosine schedule.
    val_fraction : float      share of the samples held out for validation, in (0, 0.5].
    eval_every : int          iterations between validations.
    patience : int            validations without improvement before stopping early (0 = never).
    checkpoint_every : int    iterations between checkpoints.
    seed : int                the run seed.
    dtype : str               "float32" (training; the saved model evaluates in float64) or "float64".
    model : HybridConfig
    """

    iterations: int = bounded(20000, ge=1, integer=True)
    batch_size: int = bounded(256, ge=1, integer=True)
    lr: float = bounded(1e-3, gt=0)
    lr_schedule: str = choice("cosine", LR_SCHEDULES)
    lr_min: float = bounded(1e-5, gt=0)
    val_fraction: float = bounded(0.1, gt=0, le=0.5)
    eval_every: int = bounded(250, ge=1, integer=True)
    patience: int = bounded(20, ge=0, integer=True)
    checkpoint_every: int = bounded(500, ge=1, integer=True)
    seed: int = bounded(0, ge=0, integer=True)
    dtype: str = choice("float32", ("float32", "float64"))
    model: HybridConfig = field(default_factory=HybridConfig)

    def __post_init__(self) -> None:
        validate_fields(self)
        if isinstance(self.model, Mapping):
            object.__setattr__(self, "model", HybridConfig.from_dict(self.model))
        if not isinstance(self.model, HybridConfig):
            raise ValueError(f"model must be a HybridConfig, got {type(self.model).__name__}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        check_keys(data, {f.name for f in fields(cls)}, "training config")
        d = dict(data)
        if "model" in d:
            d["model"] = HybridConfig.from_dict(d["model"])
        return cls(**d)


def quick_config(seed: int = 0, iterations: int | None = None) -> TrainConfig:
    """A profile small enough for CI: a 32-32 MLP (same solver and inputs), batch 32, 40 iterations."""
    return TrainConfig(
        iterations=iterations or 40,
        batch_size=32,
        eval_every=10,
        checkpoint_every=10,
        patience=0,
        seed=seed,
        model=HybridConfig(hidden=(32, 32)),
    )


@dataclass
class TrainResult:
    out_dir: Path
    metrics: dict[str, Any]
    model: HybridModel
    history: list[HistoryRecord]


# ------------------------------------------------------------------------------ metrics
def backbone_errors(pred: np.ndarray, meas: np.ndarray) -> dict[str, float]:
    """Errors between predicted and measured backbones ``(N, m, 3)``, metres: ``mean_m`` (mean
    over samples and points of the Euclidean distance), ``max_m``, ``rmse_m``, ``tip_mean_m``,
    ``tip_max_m``."""
    d = np.linalg.norm(np.asarray(pred) - np.asarray(meas), axis=-1)
    return {
        "mean_m": float(d.mean()),
        "max_m": float(d.max()),
        "rmse_m": float(np.sqrt((d**2).mean())),
        "tip_mean_m": float(d[:, -1].mean()),
        "tip_max_m": float(d[:, -1].max()),
    }


def evaluate_model(model: HybridModel, data: BackboneDataset) -> dict[str, Any]:
    """Nominal (closed-form kinematic) and hybrid errors of ``model`` on ``data``.

    Raises ``ValueError`` if the dataset's robot differs from the model's."""
    check_same_robot(model.spec, data.spec, what="dataset")
    pps = data.points_per_segment
    nominal = kin_backbone(model.spec, data.q, pps)
    hybrid = model.backbone(data.q, pps)
    nom, hyb = backbone_errors(nominal, data.backbone), backbone_errors(hybrid, data.backbone)
    return {
        "n_samples": data.n,
        "points_per_segment": pps,
        "nominal": nom,
        "hybrid": hyb,
        "mean_error_ratio": nom["mean_m"] / max(hyb["mean_m"], 1e-300),
        "units": "m",
    }


# ------------------------------------------------------------------------------ training
def _init_params(module: torch.nn.Module, gen: torch.Generator) -> None:
    """PyTorch's default Linear initialisation, drawn from ``gen``; the last layer at zero."""
    linears = [m for m in module.modules() if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for lin in linears[:-1]:
            bound = 1.0 / math.sqrt(lin.in_features)
            lin.weight.uniform_(-bound, bound, generator=gen)
            lin.bias.uniform_(-bound, bound, generator=gen)
        linears[-1].weight.zero_()
        linears[-1].bias.zero_()


def _split(n: int, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n_val = max(1, int(round(val_fraction * n)))
    if n - n_val < 1:
        raise ValueError(f"dataset has {n} samples: too few for a train/validation split")
    perm = rng.permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _lr_at(cfg: TrainConfig, it: int) -> float:
    if cfg.lr_schedule == "constant":
        return cfg.lr
    frac = min(it / cfg.iterations, 1.0)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * frac))


def _save_torch(path: Path, obj: object) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes_atomic(path, buf.getvalue())


def _val_error(module: HybridBackbone, q: torch.Tensor, bb: torch.Tensor, pps: int, chunk: int = 1024) -> float:
    total = 0.0
    with torch.no_grad():
        for a in range(0, q.shape[0], chunk):
            pred = module(q[a : a + chunk], pps)
            total += float(torch.linalg.vector_norm(pred - bb[a : a + chunk], dim=-1).sum())
    return total / (q.shape[0] * bb.shape[1])


def train_residual(
    data: BackboneDataset,
    out_dir: str | os.PathLike[str],
    config: TrainConfig | None = None,
    resume: bool = False,
    progress: ProgressCallback | None = None,
    threads: int | None = None,
    stop_after: int | None = None,
    on_eval: Callable[[HistoryRecord], None] | None = None,
) -> TrainResult:
    """Train ``f_theta`` on ``data`` and write the model folder ``out_dir`` (module docstring).

    Parameters
    ----------
    data : BackboneDataset
    out_dir : folder for model.pt, config.json, metrics.json, checkpoint.pt, figures.
    config : TrainConfig (default: the paper's settings).
    resume : continue from ``out_dir/checkpoint.pt`` (must have the same config, except
        ``iterations``, and the same data); without it an existing checkpoint is an error.
    progress : ``progress(iteration, iterations, "train-residual", info)`` after every iteration
        (info: the running loss and the last validation error).
    threads : torch intra-op threads while training (None: leave as is); the previous count is
        restored on return.
    stop_after : raise ``KeyboardInterrupt`` after this many iterations of this call (to test
        interruption; the checkpoint and model are written first).
    on_eval : called with each history record.
    """
    cfg = config or TrainConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with torch_threads(threads):
        return _train(data, out, cfg, resume, progress, stop_after, on_eval)


def _train(
    data: BackboneDataset,
    out: Path,
    cfg: TrainConfig,
    resume: bool,
    progress: ProgressCallback | None,
    stop_after: int | None,
    on_eval: Callable[[HistoryRecord], None] | None,
) -> TrainResult:
    prov = provenance()  # the code that trains, recorded before a long run (the checkout may change)
    dtype = torch.float32 if cfg.dtype == "float32" else torch.float64
    spec = data.spec
    pps = data.points_per_segment
    digest = data.digest()
    ckpt_path = out / "checkpoint.pt"

    ss = np.random.SeedSequence(cfg.seed)
    split_ss, torch_ss = ss.spawn(2)
    train_idx, val_idx = _split(data.n, cfg.val_fraction, np.random.default_rng(split_ss))
    gen = torch.Generator().manual_seed(int(torch_ss.generate_state(1, np.uint64)[0] % (2**63)))

    module = HybridBackbone(spec, cfg.model, residual=True)
    _init_params(module, gen)
    module = module.to(dtype)
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr)
    history: list[HistoryRecord] = []
    it0 = 0
    best_val = math.inf
    best_iter = 0
    best_state = copy.deepcopy(module.state_dict())
    bad_evals = 0
    elapsed0 = 0.0
    run_loss0, run_n0 = 0.0, 0

    if ckpt_path.exists():
        if not resume:
            raise ValueError(
                f"{ckpt_path} exists: pass resume=True (--resume) to continue that run, or choose another output folder"
            )
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        if ck.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{ckpt_path}: not a cwbc training checkpoint")
        old = TrainConfig.from_dict(ck["config"])
        if replace(old, iterations=cfg.iterations) != cfg:
            raise ValueError(
                f"{ckpt_path} was written with a different training config; resume needs the same settings "
                f"(only iterations may change). Checkpoint: {old.to_dict()}"
            )
        if ck["data_digest"] != digest:
            raise ValueError(f"{ckpt_path} was trained on different data (digest {ck['data_digest']} vs {digest})")
        consts = {name for name, _ in module.named_buffers()} - set(module.state_dict())
        module.load_state_dict({k: v for k, v in ck["model_state"].items() if k not in consts})
        opt.load_state_dict(ck["optimizer"])
        gen.set_state(ck["generator_state"])
        history = list(ck["history"])
        it0 = int(ck["iteration"])
        best_val = float(ck["best_val"])
        best_iter = int(ck["best_iteration"])
        best_state = {k: v for k, v in ck["best_state"].items() if k not in consts}
        bad_evals = int(ck["bad_evals"])
        elapsed0 = float(ck["elapsed_s"])
        run_loss0, run_n0 = ck.get("running_loss", [0.0, 0])

    q_all = torch.tensor(data.q, dtype=dtype)
    bb_all = torch.tensor(data.backbone, dtype=dtype)
    q_tr, bb_tr = q_all[train_idx], bb_all[train_idx]
    q_va, bb_va = q_all[val_idx], bb_all[val_idx]
    n_tr = q_tr.shape[0]

    config_record = {
        "train": cfg.to_dict(),
        "robot_toml": spec.to_toml_string(),
        "points_per_segment": pps,
        "data": {
            "digest": digest,
            "n_samples": data.n,
            "n_train": int(n_tr),
            "n_val": int(len(val_idx)),
            "meta": data.meta,
        },
        "val_indices": val_idx.tolist(),
    }
    write_json_atomic(out / "config.json", config_record)

    def checkpoint(it: int, elapsed: float) -> None:
        _save_torch(
            ckpt_path,
            {
                "format": CHECKPOINT_FORMAT,
                "config": cfg.to_dict(),
                "data_digest": digest,
                "iteration": it,
                "model_state": module.state_dict(),
                "best_state": best_state,
                "best_val": best_val,
                "best_iteration": best_iter,
                "bad_evals": bad_evals,
                "optimizer": opt.state_dict(),
                "generator_state": gen.get_state(),
                "history": history,
                "elapsed_s": elapsed,
                "running_loss": [run_loss, run_n],
            },
        )

    def best_model() -> HybridModel:
        info = {"best_iteration": best_iter, "best_val_mean_m": best_val, "data_digest": digest}
        return HybridModel(spec, cfg.model, best_state, pps, info=info)

    t_start = time.perf_counter()
    it = it0
    stopped_early = False
    run_loss, run_n = float(run_loss0), int(run_n0)  # running training loss since the last validation
    bar = _Bar(progress, cfg.iterations, it0)
    if it0 == 0 and not history:  # the untrained model (= the nominal one) is the first candidate
        val0 = _val_error(module.eval(), q_va, bb_va, pps)
        history.append(
            {
                "iteration": 0,
                "train_loss_m": None,
                "train_mean_m": None,
                "val_mean_m": val0,
                "lr": cfg.lr,
                "elapsed_s": 0.0,
            }
        )
        best_val, best_iter = val0, 0
    try:
        with bar:
            module.train()
            while it < cfg.iterations:
                for g in opt.param_groups:
                    g["lr"] = _lr_at(cfg, it)
                idx = torch.randint(n_tr, (min(cfg.batch_size, n_tr),), generator=gen)
                pred = module(q_tr[idx], pps)
                loss = torch.linalg.vector_norm(pred - bb_tr[idx], dim=-1).sum(-1).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                it += 1
                lv = float(loss.detach())
                if not math.isfinite(lv):
                    raise FloatingPointError(f"training loss became {lv} at iteration {it}; lower lr")
                run_loss += lv
                run_n += 1
                if it % cfg.eval_every == 0 or it == cfg.iterations:
                    module.eval()
                    val = _val_error(module, q_va, bb_va, pps)
                    module.train()
                    rec: HistoryRecord = {
                        "iteration": it,
                        "train_loss_m": run_loss / run_n,
                        "train_mean_m": run_loss / run_n / bb_tr.shape[1],
                        "val_mean_m": val,
                        "lr": _lr_at(cfg, it - 1),
                        "elapsed_s": elapsed0 + time.perf_counter() - t_start,
                    }
                    history.append(rec)
                    run_loss, run_n = 0.0, 0
                    if val < best_val:
                        best_val, best_iter, bad_evals = val, it, 0
                        best_state = copy.deepcopy(module.state_dict())
                    else:
                        bad_evals += 1
                    log.info(
                        "iteration %d: validation mean backbone error %.4f mm (best %.4f mm at %d)",
                        it,
                        val * 1e3,
                        best_val * 1e3,
                        best_iter,
                    )
                    if on_eval is not None:
                        on_eval(rec)
                    bar.note(f"val {val * 1e3:.3f} mm (best {best_val * 1e3:.3f})")
                    if cfg.patience and bad_evals >= cfg.patience:
                        stopped_early = True
                bar.update(it, lv / bb_tr.shape[1])
                if it % cfg.checkpoint_every == 0 or stopped_early or it == cfg.iterations:
                    checkpoint(it, elapsed0 + time.perf_counter() - t_start)
                if stopped_early:
                    break
                if stop_after is not None and it - it0 >= stop_after:
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        checkpoint(it, elapsed0 + time.perf_counter() - t_start)
        if history:
            best_model().save(out / "model.pt")
        raise

    elapsed = elapsed0 + time.perf_counter() - t_start
    model = best_model()
    model.save(out / "model.pt")
    val_data = data.subset(val_idx)
    metrics = {
        "validation": evaluate_model(model, val_data),
        "training": {
            "iterations_run": it,
            "iterations_config": cfg.iterations,
            "best_iteration": best_iter,
            "stopped_early": stopped_early,
            "time_s": elapsed,
            "torch_threads": torch.get_num_threads(),
            "n_train": int(n_tr),
            "n_val": int(len(val_idx)),
        },
        "data": {"digest": digest, "n": int(data.n)},
        "units": "m",
        "provenance": prov,
    }
    write_json_atomic(out / "metrics.json", metrics)
    _write_history(out / "history.csv", history)
    try:
        plot_learning_curve(history, metrics, out / "learning_curve.png")
    except Exception as exc:  # noqa: BLE001 - a figure must not lose a trained model
        log.warning("learning curve not written: %s", exc)
    return TrainResult(out, metrics, model, history)


def _write_history(path: Path, history: list[HistoryRecord]) -> None:
    buf = io.StringIO()
    cols = ["iteration", "train_loss_m", "train_mean_m", "val_mean_m", "lr", "elapsed_s"]
    w = csv.DictWriter(buf, fieldnames=cols)
    w.writeheader()
    for r in history:
        row: Mapping[str, object] = r
        w.writerow({k: row[k] for k in cols})
    write_text_atomic(path, buf.getvalue())


def plot_learning_curve(history: list[HistoryRecord], metrics: dict[str, Any], path: Path) -> None:
    """Training and validation mean backbone error (mm, log scale) against iterations."""
    it = [r["iteration"] for r in history]
    fig = new_figure((7, 4.2))
    ax = fig.subplots()
    tr = [(r["iteration"], r["train_mean_m"] * 1e3) for r in history if r["train_mean_m"] is not None]
    ax.semilogy([a for a, _ in tr], [b for _, b in tr], label="train (minibatch mean, running)")
    ax.semilogy(it, [r["val_mean_m"] * 1e3 for r in history], label="validation (hybrid)")
    v = metrics["validation"]
    ax.axhline(v["nominal"]["mean_m"] * 1e3, color="k", ls="--", lw=1, label="validation (nominal model)")
    ax.axhline(v["hybrid"]["mean_m"] * 1e3, color="tab:green", ls=":", lw=1, label="best hybrid (float64)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean backbone error (mm)")
    ax.set_title(
        f"hybrid model: nominal {v['nominal']['mean_m'] * 1e3:.2f} mm -> hybrid "
        f"{v['hybrid']['mean_m'] * 1e3:.3f} mm ({v['mean_error_ratio']:.1f}x)"
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path, dpi=110, tight=False)


class _Bar:
    """Reports the iteration, the running loss and the last validation error to ``progress``."""

    def __init__(self, progress: ProgressCallback | None, total: int, start: int) -> None:
        self.progress, self.total, self.start = progress, total, start
        self._note = ""

    def __enter__(self) -> _Bar:
        if self.progress is not None:
            self.progress(self.start, self.total, "train-residual")
        return self

    def update(self, it: int, mean_m: float) -> None:
        if self.progress is not None:
            self.progress(it, self.total, "train-residual", f"loss {mean_m * 1e3:.3f} mm/pt  {self._note}")

    def note(self, text: str) -> None:
        self._note = text

    def __exit__(self, *exc: object) -> Literal[False]:
        return False
