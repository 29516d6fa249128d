"""``diffproj train {cvae,mlp}``: training through the unrolled projection.

The losses (``learn.losses``, per sample, vmapped here): CVAE (supervised)
reconstruction + beta KL + s residual_sum, MLP (self-supervised) the paper's meta-cost c_res(xi_K) + w ||xd_K - v_des|| (``objective="meta-cost"``,
the default) or residual_sum + w_speed speed_term (``"residual-sum"``), where residual_sum adds c_res over the K unrolled projection iterations, started
from the network's multipliers, and the projection uses the driving configuration (same
ellipse and limits as inference). ``projection=False`` is the ablation: K = 0, the losses see
the QP output only. The network's sizes come from the planner configuration
(``ModelConfig.for_planner``), the rest of its shape from ``TrainConfig.model``.

beta rises linearly from 0 to ``beta`` over the first ``beta_warmup`` of the steps. AdamW with
a cosine learning-rate decay and gradient clipping. Every ``checkpoint_every`` steps the model,
optimiser state, step and loss history are written atomically; a re-run resumes from there.
Batches and noise are functions of (seed, step), so a resumed run equals an uninterrupted one.
``checkpoint.json`` holds the SHA-256 of ``checkpoint.eqx`` and ``best.eqx``, checked before
a resume (a damaged file is named, never loaded), and a run holds ``DIR/.lock``
(``io.RunLock``), so two trainings cannot write into one directory at once.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..config import PlannerConfig, ConfigMixin, unit_field, require
from ..io import OutputPathError, RunLock, atomic_write_bytes, atomic_write_json, run_directory
from ..planner import Planner
from ..scene import Scene
from .data import load_dataset, read_manifest
from .losses import GRADIENTS, MLP_OBJECTIVES, cvae_loss, mlp_loss
from .models import CVAE, BehaviourMLP, ModelConfig
from .weights import model_bytes, save_weights


@dataclass(frozen=True)
class TrainConfig(ConfigMixin):
    kind: str = unit_field("cvae", "-", "'cvae' (supervised) or 'mlp' (self-supervised)")
    projection: bool = unit_field(True, "-", "train through the projection (False: the ablation)")
    model: ModelConfig = field(default_factory=ModelConfig,
                               metadata={"unit": "-", "doc": "network widths and scales; sizes and v_max "
                                                             "are set from the planner configuration"})
    batch_size: int = unit_field(128, "-", "samples per step")
    steps: int = unit_field(1500, "-", "optimiser steps")
    learning_rate: float = unit_field(1e-3, "-", "peak AdamW learning rate")
    weight_decay: float = unit_field(6e-5, "-", "AdamW weight decay")
    clip_norm: float = unit_field(1.0, "-", "global gradient-norm clip")
    unroll: int = unit_field(10, "-", "projection iterations unrolled in the loss (paper: 20 CVAE, 10 MLP)")
    detached: int = unit_field(0, "-", "projection iterations run before the unrolled ones with their gradient "
                               "stopped (truncated backpropagation; one penalty ramp over both); 0: none")
    gradient: str = unit_field("unrolled", "-", "'unrolled': the data term at the K-th iterate, differentiated "
                               "through the iterations; 'implicit': at the polished fixed point, by the "
                               "implicit function theorem (learn.losses)")
    beta: float = unit_field(1.0, "-", "final KL weight")
    beta_warmup: float = unit_field(0.3, "-", "fraction of the steps over which beta rises from 0")
    residual_weight: float = unit_field(0.05, "1/m", "s: weight of the summed residuals (CVAE)")
    speed_weight: float = unit_field(0.5, "s/m", "weight of the RMS speed term (MLP, objective 'residual-sum')")
    objective: str = unit_field("meta-cost", "-", "MLP loss: 'meta-cost' (the paper's: c_res of the last iterate + "
                                "meta_weight x L2 speed deviation) or 'residual-sum' (c_res summed over the "
                                "unrolled iterations + speed_weight x RMS speed deviation); the CVAE ignores it")
    meta_weight: float = unit_field(0.01, "s/m", "w of the meta-cost objective: weight of ||xd - v_des||_2 over "
                                    "the trajectory's samples (MLP, objective 'meta-cost')")
    lane_weight: float = unit_field(0.0, "1/m^2", "weight of the lane-keeping term (MLP; 0: none)")
    lane_band: float = unit_field(1.0, "m", "the lane-keeping term penalises positions this close to a "
                                            "road edge")
    seed: int = unit_field(0, "-", "initialisation, batches and noise")
    checkpoint_every: int = unit_field(100, "-", "steps between checkpoints")
    validation_fraction: float = unit_field(0.1, "-", "share of the episodes held out whole for validation "
                                                      "and model selection (the highest seeds)")

    def __post_init__(self) -> None:
        cls = type(self)
        require(self.kind in ("cvae", "mlp"), cls, "kind", f"must be 'cvae' or 'mlp', got {self.kind!r}")
        require(isinstance(self.model, ModelConfig), cls, "model",
                 f"must be a ModelConfig, got {type(self.model).__name__}")
        for name in ("batch_size", "steps", "checkpoint_every"):
            v = getattr(self, name)
            require(isinstance(v, int) and not isinstance(v, bool) and v >= 1, cls, name,
                     f"must be an integer >= 1, got {v!r}")
        require(isinstance(self.unroll, int) and self.unroll >= 1, cls, "unroll", "must be an integer >= 1")
        require(isinstance(self.detached, int) and not isinstance(self.detached, bool) and self.detached >= 0,
                cls, "detached", f"must be an integer >= 0, got {self.detached!r}")
        require(self.detached == 0 or (self.projection and self.gradient == "unrolled"), cls, "detached",
                "detached iterations need the projection and gradient 'unrolled'")
        require(0.0 <= self.validation_fraction < 1.0, cls, "validation_fraction", "must be in [0, 1)")
        require(self.gradient in GRADIENTS, cls, "gradient", f"must be one of {GRADIENTS}, got {self.gradient!r}")
        require(self.objective in MLP_OBJECTIVES, cls, "objective",
                f"must be one of {MLP_OBJECTIVES}, got {self.objective!r}")
        for name in ("meta_weight", "residual_weight", "speed_weight"):
            value = getattr(self, name)
            require(np.isfinite(value) and value >= 0.0, cls, name, f"must be a finite number >= 0, got {value!r}")
        require(self.lane_weight >= 0.0, cls, "lane_weight", f"must be >= 0, got {self.lane_weight}")
        require(self.lane_band > 0.0, cls, "lane_band", f"must be > 0 m, got {self.lane_band}")
        require(self.lane_weight == 0.0 or self.kind == "mlp", cls, "lane_weight",
                "the lane-keeping term belongs to the MLP (self-supervised) loss")
        require(self.gradient == "unrolled" or self.projection, cls, "gradient",
                "'implicit' needs the projection (projection=True)")

    @classmethod
    def from_dict(cls, values):
        values = dict(values)
        if isinstance(values.get("model"), dict):
            values["model"] = ModelConfig.from_dict(values["model"])
        return super().from_dict(values)

    def model_config(self, planner: PlannerConfig) -> ModelConfig:
        """``model`` with the sizes and v_max of ``planner`` (the network to initialise)."""
        return self.model.for_planner(planner)


TRAIN_PRESETS = {
    "cpu": TrainConfig(),
    # the paper's sizes (4 x 2048, batch 8000); meant for a GPU
    "gpu": TrainConfig(model=ModelConfig(hidden=2048, depth=4), batch_size=8000, steps=20000,
                       learning_rate=2e-4, unroll=20),
}


def _scenes(rows) -> Scene:
    return Scene(ego=rows["ego"], lanes=rows["lanes"], obstacles=rows["obstacles"], mask=rows["mask"],
                 v_des=rows["v_des"])


def loss_fn(model, rows, key, beta, planner: Planner, cfg: TrainConfig):
    """(scalar loss, parts) for a batch of dataset rows (dict of arrays): the per-sample
    losses of ``learn.losses``, averaged over the batch."""
    unroll = cfg.unroll if cfg.projection else 0
    scenes = _scenes(rows)
    obs = rows["observation"]
    solver = planner.solver
    if cfg.kind == "cvae":
        mean, std = jax.vmap(model.encode)(obs, rows["expert"])
        z = mean + std * jax.random.normal(key, mean.shape, mean.dtype)
        p, lam = jax.vmap(model.decode)(z, obs)
        loss, parts = jax.vmap(lambda mu, sd, pp, ll, sc, ex: cvae_loss(
            mu, sd, pp, ll, sc, ex, solver, beta=beta, residual_weight=cfg.residual_weight, iterations=unroll,
            gradient=cfg.gradient, detached=cfg.detached))(
            mean, std, p, lam, scenes, rows["expert"])
    else:
        p, lam = jax.vmap(model)(obs)
        loss, parts = jax.vmap(lambda pp, ll, sc: mlp_loss(
            pp, ll, sc, solver, speed_weight=cfg.speed_weight, iterations=unroll,
            gradient=cfg.gradient, lane_weight=cfg.lane_weight, lane_band=cfg.lane_band,
            objective=cfg.objective, meta_weight=cfg.meta_weight, detached=cfg.detached))(p, lam, scenes)
    return jnp.mean(loss), {k: jnp.mean(v) for k, v in parts.items()}


def make_optimizer(cfg: TrainConfig):
    schedule = optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps, alpha=0.05)
    return optax.chain(optax.clip_by_global_norm(cfg.clip_norm),
                       optax.adamw(schedule, weight_decay=cfg.weight_decay))


def init_model(cfg: TrainConfig, planner_config: PlannerConfig):
    key = jax.random.PRNGKey(cfg.seed)
    mc = cfg.model_config(planner_config)
    return CVAE(mc, key=key) if cfg.kind == "cvae" else BehaviourMLP(mc, key=key)


def _batch_indices(n: int, batch: int, step: int, seed: int) -> np.ndarray:
    per_epoch = max(1, n // batch)
    epoch, k = divmod(step, per_epoch)
    perm = np.random.default_rng([seed, epoch]).permutation(n)
    idx = perm[k * batch:(k + 1) * batch]
    return idx if idx.size == batch else perm[:batch]


def split_rows(data: dict[str, np.ndarray], fraction: float):
    """(train, validation) by whole episodes: the rows of the highest ``round(fraction x S)``
    of the S distinct episode seeds are held out. A collection numbers the episodes of every
    road and density alike (seed, seed + 1, ...), so each road and density loses the same
    episodes and validation never shares an episode with training."""
    seeds = np.unique(data["seed"])
    n_val = int(round(len(seeds) * fraction))
    if fraction > 0 and n_val == 0 and len(seeds) > 1:
        n_val = 1
    held = np.isin(data["seed"], seeds[len(seeds) - n_val:]) if n_val else np.zeros(len(data["seed"]), bool)
    return ({k: v[~held] for k, v in data.items()}, {k: v[held] for k, v in data.items()})


def _beta(cfg: TrainConfig, step: int) -> float:
    warm = max(1, int(cfg.beta_warmup * cfg.steps))
    return cfg.beta * min(1.0, step / warm)


#: validation rows evaluated per call (the whole validation set is used, chunk by chunk)
VALIDATION_CHUNK = 512


@functools.lru_cache(maxsize=4)
def _compiled_steps(planner_config: PlannerConfig, cfg: TrainConfig):
    """(optimizer, train_step, eval_loss), the steps jitted once per (planner config, training
    config): a resumed or repeated run in the same process reuses the compiled steps."""
    planner = Planner(planner_config)
    opt = make_optimizer(cfg)

    @eqx.filter_jit
    def train_step(model, opt_state, rows, key, beta):
        (loss, parts), grads = eqx.filter_value_and_grad(loss_fn, has_aux=True)(model, rows, key, beta, planner, cfg)
        updates, opt_state = opt.update(grads, opt_state, eqx.filter(model, eqx.is_array))
        model = eqx.apply_updates(model, updates)
        gnorm = optax.tree.norm(grads)
        return model, opt_state, loss, parts, gnorm

    @eqx.filter_jit
    def eval_loss(model, rows, key, beta):
        return loss_fn(model, rows, key, beta, planner, cfg)

    return opt, train_step, eval_loss


def same_run(stored: Any, run_id: dict[str, Any]) -> bool:
    """Whether a checkpoint's stored run id is ``run_id``; its planner config is read through
    ``PlannerConfig.from_dict``, so the flat projection form of stored files matches too."""
    if stored == run_id:
        return True
    if not isinstance(stored, dict) or set(stored) != set(run_id):
        return False
    try:
        planner = json.loads(json.dumps(PlannerConfig.from_dict(stored["planner"]).to_dict()))
    except (ValueError, TypeError, AttributeError):
        return False
    return {**stored, "planner": planner} == run_id


def train(data_dir: str | Path, out: str | Path, cfg: TrainConfig, planner_config: PlannerConfig, *,
          progress: bool = True, steps: int | None = None) -> dict[str, Any]:
    """Train (or resume) into ``out``; ``steps`` stops early (for tests) without changing cfg.

    Returns {"model", "history", "steps", "best"}: with validation rows, "model" is the one
    with the lowest validation loss at a checkpoint (also in ``out/best.eqx``; "best" gives
    its step and loss), else the last one."""
    try:
        out = run_directory(out)
    except OutputPathError as exc:
        raise ValueError(str(exc)) from None
    with RunLock(out):
        return _train_locked(data_dir, out, cfg, planner_config, progress=progress, steps=steps)


def _checked_bytes(path: Path, sha: str | None, meta_path: Path) -> bytes:
    """The bytes of a checkpoint file, refused (one line naming it) when missing or not the
    file ``meta_path`` describes."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path} cannot be read ({exc.strerror}), but {meta_path} refers to it: delete "
                         f"{meta_path} to start the run again") from None
    if sha is not None and hashlib.sha256(data).hexdigest() != sha:
        raise ValueError(f"{path} does not match the checksum in {meta_path} ({len(data)} bytes; truncated or "
                         f"altered): delete {path.name} and {meta_path.name} to start the run again")
    return data


def _train_locked(data_dir, out: Path, cfg: TrainConfig, planner_config: PlannerConfig, *, progress: bool,
                  steps: int | None) -> dict[str, Any]:
    from tqdm import tqdm

    data = load_dataset(data_dir)
    train_rows, val_rows = split_rows(data, cfg.validation_fraction)
    n = train_rows["observation"].shape[0]
    if n < cfg.batch_size:
        raise ValueError(f"{data_dir} has {n} training rows, fewer than batch_size {cfg.batch_size}")
    dataset_id = [s["sha256"][:12] for s in read_manifest(data_dir)["shards"]]
    model = init_model(cfg, planner_config)
    opt, train_step, eval_loss = _compiled_steps(planner_config, cfg)
    opt_state = opt.init(eqx.filter(model, eqx.is_array))
    state_path, meta_path, best_path = out / "checkpoint.eqx", out / "checkpoint.json", out / "best.eqx"
    history: list[dict[str, float]] = []
    start = 0
    best: dict[str, float] | None = None  # {"step", "val_loss"} of the model in best.eqx
    best_model = None
    run_id = {"train": cfg.to_dict(), "planner": json.loads(json.dumps(planner_config.to_dict())),
              "dataset": dataset_id}
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
            if not isinstance(meta, dict) or not {"run", "step", "history"} <= set(meta):
                raise ValueError("not a checkpoint description")
        except (ValueError, UnicodeDecodeError) as exc:
            raise ValueError(f"{meta_path} is not a valid checkpoint file ({exc}): delete it (and "
                             f"{state_path.name}) to start the run again") from None
        if not same_run(meta.get("run"), run_id):
            raise ValueError(f"{out} holds a checkpoint of another run (different config or data); "
                             "use another --out directory")
        state_bytes = _checked_bytes(state_path, meta.get("state_sha256"), meta_path)
        best = meta.get("best")
        best_bytes = _checked_bytes(best_path, meta.get("best_sha256"), meta_path) if best is not None else None
        try:
            model, opt_state = eqx.tree_deserialise_leaves(io.BytesIO(state_bytes), (model, opt_state))
            start, history = int(meta["step"]), list(meta["history"])
            if best_bytes is not None:
                best_model = eqx.tree_deserialise_leaves(io.BytesIO(best_bytes), model)
        except (RuntimeError, ValueError, TypeError, KeyError) as exc:
            raise ValueError(f"{out}: the checkpoint cannot be loaded ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''}): delete {state_path.name} and "
                             f"{meta_path.name} to start the run again") from None
        print(f"resuming {out} at step {start}", file=sys.stderr)

    def as_jax(rows, idx=None):
        return {k: jnp.asarray(v if idx is None else v[idx]) for k, v in rows.items()
                if k not in ("seed", "step")}

    val_n = val_rows["observation"].shape[0]
    val_chunks = [as_jax(val_rows, np.arange(i, min(i + VALIDATION_CHUNK, val_n)))
                  for i in range(0, val_n, VALIDATION_CHUNK)]

    def validation(model):
        """(loss, parts) over every validation row, in chunks, at the final beta."""
        totals: dict[str, float] = {}
        for chunk in val_chunks:
            weight = chunk["observation"].shape[0] / val_n
            loss, parts = eval_loss(model, chunk, jax.random.PRNGKey(0), cfg.beta)
            values = {"val_loss": loss} | {f"val_{name}": part for name, part in parts.items()}
            for k, v in values.items():
                totals[k] = totals.get(k, 0.0) + weight * float(v)
        return totals

    def save_checkpoint(step):
        state = model_bytes((model, opt_state))
        atomic_write_bytes(state_path, state)
        best_sha = hashlib.sha256(best_path.read_bytes()).hexdigest() if best is not None else None
        atomic_write_json(meta_path, {"run": run_id, "step": step, "history": history, "best": best,
                                      "state_sha256": hashlib.sha256(state).hexdigest(), "best_sha256": best_sha})
        write_loss_curve(out / "loss_curve.png", history, cfg)

    stop = cfg.steps if steps is None else min(cfg.steps, steps)
    base_key = jax.random.PRNGKey(cfg.seed + 1)
    bar = tqdm(range(start, stop), desc=f"train {cfg.kind}", unit="step", file=sys.stderr, disable=not progress)
    for step in bar:
        idx = _batch_indices(n, cfg.batch_size, step, cfg.seed)
        key = jax.random.fold_in(base_key, step)
        beta = _beta(cfg, step)
        model, opt_state, loss, parts, gnorm = train_step(model, opt_state, as_jax(train_rows, idx), key,
                                                          jnp.asarray(beta, jnp.float32))  # traced: no recompiles
        loss = float(loss)
        if not np.isfinite(loss):
            raise FloatingPointError(f"training loss became {loss} at step {step}; last good checkpoint: "
                                     f"{meta_path} (lower --learning-rate or --unroll)")
        entry = {"step": step + 1, "loss": loss, "grad_norm": float(gnorm), "beta": beta} | {
            k: float(v) for k, v in parts.items()}
        last = (step + 1) % cfg.checkpoint_every == 0 or step + 1 == stop
        if last and val_chunks:
            entry |= validation(model)
            if best is None or entry["val_loss"] < best["val_loss"]:
                best, best_model = {"step": step + 1, "val_loss": entry["val_loss"]}, model
                atomic_write_bytes(best_path, model_bytes(model))
        history.append(entry)
        bar.set_postfix_str(f"loss {loss:.4g}")
        if last:
            save_checkpoint(step + 1)
    bar.close()
    if best_model is None:
        return {"model": model, "history": history, "steps": stop, "best": None}
    return {"model": best_model, "history": history, "steps": stop, "best": best}


def write_loss_curve(path: Path, history: list[dict[str, float]], cfg: TrainConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    steps = [h["step"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, [h["loss"] for h in history], lw=0.8, label="train loss")
    val = [(h["step"], h["val_loss"]) for h in history if "val_loss" in h]
    if val:
        ax.plot(*zip(*val), "o-", ms=3, label="validation loss")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(f"{cfg.kind}{'' if cfg.projection else ' (no projection)'}: unroll {cfg.unroll}, batch {cfg.batch_size}")
    ax.legend()
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def export_weights(out: str | Path, name: str, result: dict[str, Any], cfg: TrainConfig,
                   metadata: dict[str, Any]) -> Path:
    return save_weights(Path(out) / name, cfg.kind, result["model"],
                        {"train": cfg.to_dict(), "steps": result["steps"], "selected": result.get("best"),
                         "final_loss": result["history"][-1]["loss"] if result["history"] else None} | metadata)
