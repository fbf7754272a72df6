"""The learned end-to-end policy baseline (Kasaei et al. 2025, "Comparison Study": the paper's
strongest baseline) and its training.

An MLP ``(actuation, downsampled backbone, target tip, target shape) -> next actuation``
(Tanh-scaled into the limits), trained offline by :func:`train_policy` *through* a
differentiable torch kinematic model (:mod:`cwbc.control._policy_torch`) with a loss on tip
error, actuation change and shape change (plus an optional static-obstacle term).  Its
training data size and wall time are recorded: the comparison is accuracy against the cost of
training.  :class:`LearnedPolicy` runs the trained network as a
:class:`~cwbc.control.Controller` (numpy in the loop).

Shapes: T horizon, nq actuation size, m backbone points.  torch is imported only by the
functions that need it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from .._checks import bounded, float_array, validate_fields
from ..experiment import ProgressCallback
from ..geometry import ObstacleLike
from ..io import write_text_atomic
from ..model.kinematics import backbone
from ..robot import RobotSpec
from .interface import ControlInfo, _Bounds
from .validation import validate_instance, validate_q, validate_seed, validate_shape_ref, validate_tip_ref

if TYPE_CHECKING:
    import torch

__all__ = [
    "PolicyConfig",
    "LearnedPolicy",
    "PolicyTraining",
    "train_policy",
    "load_policy",
]


@dataclass(frozen=True)
class PolicyConfig:
    """Settings of the learned end-to-end policy and its training (:func:`train_policy`).

    hidden : hidden layer widths of the MLP (LeakyReLU).
    input_points_per_segment : backbone points per segment fed to the network (downsampled;
        must divide the controller's ``points_per_segment``).
    n_states : size of the training set: sampled (actuation, target actuation) pairs.
    iterations, batch, lr : Adam training schedule (lr decays by 10x, cosine, over the run).
    w_tip, w_u, w_shape : loss weights on the squared tip error, actuation change and mean
        squared backbone-point distance to the shape target (all in mm^2).
    w_shape_change : the shape weight when the shape target is the current backbone (no shape
        reference: "do not deform more than needed"), as the MPC's w_shape / w_tip = 0.1; the
        network tells the two cases apart by its inputs (target shape == current shape).
    far_fraction : fraction of training targets drawn anywhere in the limits (reaching);
        the others within ``near_scale`` (m, per entry) of the current actuation (tracking).
    shape_target_fraction : fraction of samples whose shape target is the target
        configuration's backbone (shape-constrained reaching); the others get the current
        backbone (the "shape change" term).
    obstacle : None or (x, y, z, radius) in m: a static sphere whose clearance below
        ``clearance`` is penalized with weight ``w_obs`` (per mm^2); the policy does not see
        it (a fixed obstacle, as in the paper's baseline).
    points_per_segment : the controller's backbone sampling (the runner's shape reference).
    seed : torch / numpy seed of the training run.  dt, horizon : control period and the
        reference horizon handed over by the runner (the policy uses ``tip_ref[0]``).
    """

    hidden: tuple[int, ...] = (256, 256)
    input_points_per_segment: int = bounded(2, ge=1, integer=True)
    n_states: int = bounded(50_000, ge=1, integer=True)
    iterations: int = bounded(10000, ge=1, integer=True)
    batch: int = bounded(256, ge=1, integer=True)
    lr: float = bounded(1e-3, gt=0)
    w_tip: float = bounded(1.0, ge=0)
    w_u: float = bounded(0.02, ge=0)
    w_shape: float = bounded(1.0, ge=0)
    w_shape_change: float = bounded(0.1, ge=0)
    far_fraction: float = bounded(0.5, ge=0, le=1)
    near_scale: float = bounded(3e-3, gt=0)
    shape_target_fraction: float = bounded(0.5, ge=0, le=1)
    obstacle: tuple[float, float, float, float] | None = None
    clearance: float = bounded(0.02, ge=0)
    w_obs: float = bounded(10.0, ge=0)
    points_per_segment: int = bounded(10, ge=1, integer=True)
    seed: int = bounded(0, ge=0, integer=True)
    dt: float = bounded(0.05, gt=0)
    horizon: int = bounded(10, ge=1, integer=True)

    def __post_init__(self) -> None:
        validate_fields(self)
        try:
            hidden = tuple(int(h) for h in self.hidden)
        except (TypeError, ValueError):
            raise ValueError(f"hidden must be a sequence of layer widths, got {self.hidden!r}") from None
        if not hidden or min(hidden) < 1:
            raise ValueError(f"hidden must hold at least one width >= 1, got {self.hidden!r}")
        object.__setattr__(self, "hidden", hidden)
        if self.points_per_segment % self.input_points_per_segment:
            raise ValueError(
                f"input_points_per_segment ({self.input_points_per_segment}) must divide points_per_segment "
                f"({self.points_per_segment})"
            )
        if self.obstacle is not None:
            ob = float_array(self.obstacle, "obstacle", f"None or (x, y, z, radius) in metres, got {self.obstacle!r}")
            if ob.shape != (4,) or not np.all(np.isfinite(ob)) or ob[3] < 0:
                raise ValueError(f"obstacle must be None or (x, y, z, radius >= 0) in metres, got {self.obstacle!r}")
            object.__setattr__(self, "obstacle", tuple(float(v) for v in ob))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        if self.obstacle is not None:
            d["obstacle"] = list(self.obstacle)
        else:
            d.pop("obstacle")
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown policy setting(s) {sorted(unknown)}; accepted: {sorted(names)}")
        d = dict(data)
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        return cls(**d)


def _n_inputs(spec: RobotSpec, cfg: PolicyConfig) -> int:
    mi = spec.n_segments * cfg.input_points_per_segment
    return spec.nq + 3 * mi + 3 + 3 * mi


def _make_net(spec: RobotSpec, cfg: PolicyConfig) -> torch.nn.Sequential:
    import torch

    layers: list[torch.nn.Module] = []
    n_in = _n_inputs(spec, cfg)
    for h in cfg.hidden:
        layers += [torch.nn.Linear(n_in, h), torch.nn.LeakyReLU(0.01)]
        n_in = h
    layers.append(torch.nn.Linear(n_in, spec.nq))
    return torch.nn.Sequential(*layers).double()


#: An array of either library :class:`_Scaler` normalizes: numpy (the controller) or torch (training).
_Arr = TypeVar("_Arr", np.ndarray, "torch.Tensor")


class _Scaler:
    """Input normalization and output scaling shared by training and the controller."""

    def __init__(self, spec: RobotSpec, lo: np.ndarray, hi: np.ndarray) -> None:
        self.mid = 0.5 * (lo + hi)
        self.half = 0.5 * (hi - lo)
        self.length = float(spec.rest_length)
        self.z_mid = np.array([0.0, 0.0, 0.5 * self.length])

    def inputs(self, xp: Any, q: _Arr, bb: _Arr, tip_t: _Arr, shape_t: _Arr) -> _Arr:
        """Concatenate normalized inputs; ``xp`` is the numpy module or a :class:`_TorchNS`, the
        arrays numpy or torch accordingly (same code path)."""
        n = q.shape[:-1]
        qn = (q - xp.asarray(self.mid)) / xp.asarray(self.half)

        def f(x: _Arr) -> _Arr:
            return ((x - xp.asarray(self.z_mid)) / self.length).reshape(n + (-1,))

        return (
            xp.concatenate([qn, f(bb), f(tip_t), f(shape_t)], -1)
            if xp is np
            else xp.cat([qn, f(bb), f(tip_t), f(shape_t)], -1)
        )


class _TorchNS:
    """The bits of the numpy API :class:`_Scaler` uses, for torch tensors (float64)."""

    def __init__(self) -> None:
        import torch

        self.torch = torch

    def asarray(self, x: ArrayLike) -> torch.Tensor:
        return self.torch.as_tensor(x, dtype=self.torch.float64)

    def cat(self, xs: list[torch.Tensor], dim: int) -> torch.Tensor:
        return self.torch.cat(xs, dim)


@dataclass
class PolicyTraining:
    """What training the policy cost: data size, iterations, samples seen, wall time, losses."""

    n_states: int
    iterations: int
    batch: int
    samples_seen: int
    train_time_s: float
    final_loss: float
    history: list[dict[str, float]] = field(default_factory=list)
    validation: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class LearnedPolicy(_Bounds):
    """The trained end-to-end policy as a :class:`~cwbc.control.Controller` (numpy in the loop,
    torch weights).

    ``step(q, tip_ref, shape_ref=None, obstacles=None)``: the network maps (q, the backbone at q
    downsampled, ``tip_ref[0]``, the shape target downsampled -- the shape reference, or the
    current backbone when there is none) to the next actuation, Tanh-scaled into the robot's
    limits, then clipped into the run-time bounds.  Obstacles are ignored (the training's
    obstacle, if any, is fixed).  Build with :func:`train_policy` or :func:`load_policy`.
    :attr:`info` is a :class:`~cwbc.control.ControlInfo` (no cost: the policy has no objective
    at run time).
    """

    def __init__(
        self,
        spec: RobotSpec,
        config: PolicyConfig,
        state_dict: Mapping[str, Any],
        training: PolicyTraining | None = None,
    ) -> None:
        import torch

        validate_instance(spec, RobotSpec, "spec")
        self.spec, self.config = spec, config
        self.net = _make_net(spec, config)
        self.net.load_state_dict(dict(state_dict))
        self.net.eval()
        self.training = training
        self._scaler = _Scaler(spec, spec.q_min, spec.q_max)
        pps, pin = config.points_per_segment, config.input_points_per_segment
        r = pps // pin
        self._idx = np.concatenate([i * pps + np.arange(r - 1, pps, r) for i in range(spec.n_segments)])
        # numpy copy of the weights: a forward pass without torch overhead
        self._layers = [
            (mod.weight.detach().numpy().copy(), mod.bias.detach().numpy().copy())
            for mod in self.net
            if isinstance(mod, torch.nn.Linear)
        ]
        self._init_bounds()
        self.info: ControlInfo | None = None

    def reset(self, seed: int | None = None) -> None:
        """Forget the last step's info (the policy has no state; ``seed`` is checked and unused)."""
        if seed is not None:
            validate_seed(seed)
        self.info = None

    def _forward_np(self, x: np.ndarray) -> np.ndarray:
        for i, (W, b) in enumerate(self._layers):
            x = x @ W.T + b
            if i + 1 < len(self._layers):
                x = np.where(x > 0, x, 0.01 * x)
        return self._scaler.mid + self._scaler.half * np.tanh(x)

    def act(self, q: np.ndarray, tip_target: np.ndarray, shape_target: np.ndarray | None = None) -> np.ndarray:
        """Network output for q (nq,), tip_target (3,), shape_target (m, 3) at the controller's
        points_per_segment or None (current backbone)."""
        bb = backbone(self.spec, q, self.config.points_per_segment)
        st = bb if shape_target is None else shape_target
        x = self._scaler.inputs(np, q, bb[self._idx], tip_target, st[self._idx])
        return self._forward_np(x)

    def step(
        self, q: ArrayLike, tip_ref: ArrayLike, shape_ref: ArrayLike | None = None, obstacles: ObstacleLike = None
    ) -> np.ndarray:
        t0 = time.perf_counter()
        q = validate_q(self.spec, q)
        ref = validate_tip_ref(tip_ref, None)
        sref = validate_shape_ref(shape_ref, None, self.spec.n_segments * self.config.points_per_segment)
        cmd = np.clip(self.act(q, ref[0], None if sref is None else sref[0]), self._lo, self._hi)
        self.info = ControlInfo(t_step_s=time.perf_counter() - t0)
        return cmd

    # ----------------------------------------------------------------- files
    def save(self, out: str | os.PathLike[str]) -> Path:
        """Write ``policy.pt`` (weights), ``policy.json`` (config, training record) and
        ``robot.toml`` into the folder ``out``."""
        import torch

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        tmp = out / f"policy.pt.{os.getpid()}.tmp"
        torch.save(self.net.state_dict(), tmp)
        os.replace(tmp, out / "policy.pt")
        meta = {
            "kind": "cwbc learned end-to-end policy",
            "config": self.config.to_dict(),
            "training": None if self.training is None else self.training.to_dict(),
        }
        write_text_atomic(out / "policy.json", json.dumps(meta, indent=2) + "\n")
        self.spec.to_toml(out / "robot.toml")
        return out


def load_policy(folder: str | os.PathLike[str], spec: RobotSpec | None = None) -> LearnedPolicy:
    """Load a policy written by :meth:`LearnedPolicy.save` / ``cwbc train-policy --out DIR``.

    ``spec`` (optional) must equal the robot the policy was trained for."""
    import torch

    folder = Path(folder)
    for name in ("policy.pt", "policy.json", "robot.toml"):
        if not (folder / name).exists():
            raise ValueError(
                f"{folder} is not a policy folder: {name} is missing (train one with `cwbc train-policy --out DIR`)"
            )
    meta = json.loads((folder / "policy.json").read_text(encoding="utf-8"))
    trained_for = RobotSpec.from_toml(folder / "robot.toml")
    if spec is not None and spec.to_dict() != trained_for.to_dict():
        raise ValueError(
            f"the policy in {folder} was trained for another robot ({trained_for.name}); retrain it for this one"
        )
    cfg = PolicyConfig.from_dict(meta["config"])
    tr = meta.get("training")
    training = None if tr is None else PolicyTraining(**tr)
    sd = torch.load(folder / "policy.pt", map_location="cpu", weights_only=True)
    return LearnedPolicy(trained_for if spec is None else spec, cfg, sd, training)


def _sample_pairs(
    spec: RobotSpec, cfg: PolicyConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Training set: current actuations q (N, nq), target actuations q* (N, nq) and a flag per
    sample (N,) whether the shape target is q*'s backbone (else q's)."""
    N, lo, hi = cfg.n_states, spec.q_min, spec.q_max
    q = rng.uniform(lo, hi, size=(N, spec.nq))
    q[: N // 20] = 0.0  # the straight start of every trial is well represented
    far = rng.random(N) < cfg.far_fraction
    q_far = rng.uniform(lo, hi, size=(N, spec.nq))
    q_near = np.clip(q + rng.normal(0.0, cfg.near_scale, size=(N, spec.nq)), lo, hi)
    q_star = np.where(far[:, None], q_far, q_near)
    use_shape = rng.random(N) < cfg.shape_target_fraction
    return q, q_star, use_shape


def train_policy(
    spec: RobotSpec,
    config: PolicyConfig | None = None,
    out: str | os.PathLike[str] | None = None,
    progress: ProgressCallback | None = None,
) -> LearnedPolicy:
    """Train the end-to-end policy through the differentiable kinematic model.

    Loss per sample (a = policy output, x(.) the backbone, mm units):
    ``w_tip |tip(a) - tip*|^2 + w_u |a - q|^2 + w_s mean_i |x_i(a) - shape*_i|^2`` (``w_s`` =
    ``w_shape`` for a target shape, ``w_shape_change`` for the current one)``
    (+ w_obs max(0, clearance - d(x(a), sphere))^2)``.  With ``out``, the policy is saved there
    together with ``history.csv`` (loss per logged iteration).  The training record
    (:class:`PolicyTraining`: data size, samples seen, wall time) is ``policy.training``.
    ``progress`` (a :class:`cwbc.experiment.ProgressCallback`) is called as
    ``progress(done, total, "train-policy", "loss ...")`` before the first iteration and after
    each one.  The loop runs on one torch thread (small tensors: one thread is ~10x faster than
    two contending); the caller's thread count is restored after it.
    """
    import torch

    from ..learn.threads import torch_threads
    from ._policy_torch import torch_backbone

    cfg = PolicyConfig() if config is None else config
    validate_instance(spec, RobotSpec, "spec")
    validate_instance(cfg, PolicyConfig, "config")
    t_start = time.perf_counter()
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed))
    gen = torch.Generator().manual_seed(int(cfg.seed))
    q_np, qs_np, use_shape_np = _sample_pairs(spec, cfg, rng)
    pps, pin = cfg.points_per_segment, cfg.input_points_per_segment
    dt_ = torch.float64
    q_all = torch.as_tensor(q_np, dtype=dt_)
    qs_all = torch.as_tensor(qs_np, dtype=dt_)
    with torch.no_grad():
        bb_in_all = torch_backbone(spec, q_all, pin)
        bbs_in_all = torch_backbone(spec, qs_all, pin)
        bb_all = torch_backbone(spec, q_all, pps)
        bbs_all = torch_backbone(spec, qs_all, pps)
    us = torch.as_tensor(use_shape_np)
    shape_in_all = torch.where(us[:, None, None], bbs_in_all, bb_in_all)
    shape_full_all = torch.where(us[:, None, None], bbs_all, bb_all)
    tip_all = bbs_all[:, -1, :]
    w_sh_all = torch.where(us, torch.tensor(cfg.w_shape, dtype=dt_), torch.tensor(cfg.w_shape_change, dtype=dt_))
    scaler = _Scaler(spec, spec.q_min, spec.q_max)
    tns = _TorchNS()
    x_all = scaler.inputs(tns, q_all, bb_in_all, tip_all, shape_in_all)

    net = _make_net(spec, cfg)
    with torch.no_grad():
        for mod in net:
            if isinstance(mod, torch.nn.Linear):
                bound = 1.0 / math.sqrt(mod.in_features)
                mod.weight.uniform_(-bound, bound, generator=gen)
                mod.bias.uniform_(-bound, bound, generator=gen)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    mid = torch.as_tensor(scaler.mid, dtype=dt_)
    half = torch.as_tensor(scaler.half, dtype=dt_)
    obs = None if cfg.obstacle is None else torch.as_tensor(cfg.obstacle, dtype=dt_)
    mm2 = 1e6
    history: list[dict[str, float]] = []
    loss_v = math.nan
    label = "train-policy"
    if progress is not None:
        progress(0, cfg.iterations, label, "")
    with torch_threads(1):
        for it in range(cfg.iterations):
            lr = cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * it / cfg.iterations)))
            for g in opt.param_groups:
                g["lr"] = lr
            idx = torch.randint(0, cfg.n_states, (cfg.batch,), generator=gen)
            a = mid + half * torch.tanh(net(x_all[idx]))
            bb_a = torch_backbone(spec, a, pps)
            e_tip = ((bb_a[:, -1, :] - tip_all[idx]) ** 2).sum(-1)
            e_u = ((a - q_all[idx]) ** 2).sum(-1)
            e_sh = ((bb_a - shape_full_all[idx]) ** 2).sum(-1).mean(-1)
            loss = mm2 * (cfg.w_tip * e_tip + cfg.w_u * e_u + w_sh_all[idx] * e_sh)
            if obs is not None and cfg.w_obs > 0:
                d = torch.linalg.norm(bb_a - obs[:3], dim=-1) - obs[3]
                loss = loss + mm2 * cfg.w_obs * (torch.clamp(cfg.clearance - d, min=0.0) ** 2).sum(-1)
            loss = loss.mean()
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]  # torch leaves Tensor.backward unannotated
            opt.step()
            loss_v = float(loss.item())
            if it % 100 == 0 or it == cfg.iterations - 1:
                history.append(
                    {
                        "iteration": it,
                        "loss": loss_v,
                        "tip_rms_mm": float(torch.sqrt(e_tip.detach().mean()).item() * 1e3),
                        "lr": lr,
                        "time_s": time.perf_counter() - t_start,
                    }
                )
            if progress is not None:
                progress(it + 1, cfg.iterations, label, f"loss {loss_v:.3g}")
    train_time = time.perf_counter() - t_start
    # validation on fresh pairs (one step from q toward q*): how far the policy gets
    vrng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 1]))
    vq, vqs, vus = _sample_pairs(spec, dataclasses.replace(cfg, n_states=2000), vrng)
    training = PolicyTraining(
        n_states=cfg.n_states,
        iterations=cfg.iterations,
        batch=cfg.batch,
        samples_seen=cfg.iterations * cfg.batch,
        train_time_s=train_time,
        final_loss=loss_v,
        history=history,
    )
    policy = LearnedPolicy(spec, cfg, net.state_dict(), training)
    near = ~(np.linalg.norm(vqs - vq, axis=1) > 4 * cfg.near_scale * math.sqrt(spec.nq))
    tips = backbone(spec, vqs, 1)[:, -1, :]
    bbsv = backbone(spec, vqs, pps)
    q_next = np.stack([policy.act(vq[i], tips[i], bbsv[i] if vus[i] else None) for i in range(len(vq))])
    err = np.linalg.norm(backbone(spec, q_next, 1)[:, -1, :] - tips, axis=-1)
    training.validation = {
        "one_step_tip_error_near_median_m": float(np.median(err[near])) if near.any() else math.nan,
        "one_step_tip_error_far_median_m": float(np.median(err[~near])) if (~near).any() else math.nan,
        "n": int(len(vq)),
    }
    if out is not None:
        out = Path(out)
        policy.save(out)
        lines = ["iteration,loss,tip_rms_mm,lr,time_s"] + [
            f"{h['iteration']},{h['loss']!r},{h['tip_rms_mm']!r},{h['lr']!r},{h['time_s']!r}" for h in history
        ]
        write_text_atomic(out / "history.csv", "\n".join(lines) + "\n")
    return policy
