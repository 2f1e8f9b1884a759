"""The deployable policy of a run: `<run>/policy.safetensors` + `<run>/policy.json`, written
with every policy checkpoint (`teamhoi.train.checkpoint.save_checkpoint`, in every mode) and
read by `teamhoi eval --checkpoint`.

`policy.safetensors` holds the actor (tokenisers, backbone, head), the observation normaliser
and the action log-std: exactly what acting needs (spec 4, 7), no critic, optimiser or
discriminator, and no pickle. The weights are the run's product (`evaluation_weights`:
the selected snapshot, else the Polyak average, else the last iterate). `policy.json` says
how to rebuild and feed the network: its `NetworkConfig`, the observation layout (part
widths, normalised parts, teammate padding), the stage's goal multiplier, the body, the
task variant and the versions that wrote it.
"""

from __future__ import annotations

import json
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import torch

from teamhoi.constants import GOAL_DIM, OBJECT_DIM, TEAMMATE_DIM, goal_multiplier
from teamhoi.task.env_config import BodyOptions
from teamhoi.train.atomic import atomic_write

POLICY_FILE = "policy.safetensors"
POLICY_META = "policy.json"
FORMAT = "teamhoi-policy/1"
# The trained mover team shipped with the project (issue 35): `teamhoi eval` and `teamhoi play`
# use it when no --checkpoint is given; written by `teamhoi bench mover-carry-report RUN --ship`.
SHIPPED_POLICY = Path(__file__).resolve().parents[2] / "assets" / "policies" / "mover_carry" / POLICY_FILE
# The most a shipped policy may take in the tree (issue 35: 4 MB); fp16 above it.
SHIPPED_MAX_BYTES = 4 * 1024 * 1024
# State-dict prefixes of the ActorCritic that acting needs (teamhoi.nn.actor_critic).
POLICY_PREFIXES = ("actor.", "obs_normalizer.")
POLICY_KEYS = ("action_log_std",)


def policy_tensors(model_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The acting part of an ActorCritic state dict (contiguous CPU copies)."""
    return {
        k: v.detach().cpu().contiguous().clone()
        for k, v in model_state.items()
        if k.startswith(POLICY_PREFIXES) or k in POLICY_KEYS
    }


def export_policy(payload: dict[str, Any], weights: dict[str, torch.Tensor], kind: str, run_dir: str | Path) -> Path:
    """Write `policy.safetensors` + `policy.json` of a checkpoint payload into `run_dir`;
    `weights`, `kind`: its evaluation weights (`teamhoi.train.checkpoint.evaluation_weights`)."""

    # deferred: safetensors: heavy, loaded only where this runs (the module imports without it)
    import safetensors
    from safetensors.torch import save

    run_dir = Path(run_dir)
    tensors = policy_tensors(weights)
    net = dict(payload["learner"]["network_config"])
    config = payload.get("config") or {}
    envs = config.get("envs", {})
    stage = str(envs.get("stage", "finetune"))
    try:
        teamhoi_version = version("teamhoi")
    except PackageNotFoundError:
        teamhoi_version = "unknown (not installed)"
    meta = {
        "format": FORMAT,
        "network_config": net,
        "observation_layout": {
            "proprio": int(net["proprio_dim"]),
            "object": OBJECT_DIM,
            "goal": GOAL_DIM,
            "teammate": TEAMMATE_DIM,
            "normalised_parts": list(net.get("obs_norm_parts", [])),
            "teammate_padding": net["teammate_padding"],
            "max_team_size": int(net["max_team_size"]),
            "action": int(net["action_dim"]),
        },
        "goal_multiplier": goal_multiplier(stage),
        "stage": stage,
        "body": envs.get("body", "humanoid"),
        "task_variant": envs.get("task_variant", "teamhoi"),
        "body_options": BodyOptions.from_envs(envs).as_dict(),
        "preset": config.get("preset"),
        "iteration": int(payload.get("iteration", -1)),
        "policy_version": int(payload["learner"].get("policy_version", -1)),
        "weights": kind,
        "versions": {"teamhoi": teamhoi_version, "torch": torch.__version__, "safetensors": safetensors.__version__},
    }
    atomic_write(run_dir / POLICY_FILE, lambda fh: fh.write(save(tensors, metadata={"format": FORMAT})))
    atomic_write(run_dir / POLICY_META, lambda fh: fh.write((json.dumps(meta, indent=2) + "\n").encode()))
    return run_dir / POLICY_FILE


def load_policy(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(tensors, meta) of a `policy.safetensors` (its `policy.json` beside it); the floating
    half-precision tensors of a shipped fp16 policy widened to float32, the others as stored."""
    from safetensors.torch import load_file

    p = Path(path)
    meta_path = p.with_name(POLICY_META)
    if not meta_path.is_file():
        raise FileNotFoundError(f"{p}: no {POLICY_META} beside it (network config and observation layout)")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"{meta_path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    # Only half-precision tensors (a shipped fp16 policy) are widened: float32 and float64 ones
    # (the normalisers' statistics) load as stored, so a policy acts as its checkpoint does.
    half = (torch.float16, torch.bfloat16)
    tensors = {k: v.float() if v.dtype in half else v for k, v in load_file(str(p)).items()}
    return tensors, meta


def ship_policy(source: str | Path, dest_dir: str | Path, max_bytes: int = SHIPPED_MAX_BYTES) -> Path:
    """Copy the deployable policy of `source` (a run folder, a checkpoint in one, or a
    policy.safetensors) into `dest_dir` as policy.safetensors + policy.json; stored in fp16 when
    float32 would exceed `max_bytes` (policy.json's `stored_dtype` says which), refused when
    even fp16 does."""
    from safetensors.torch import save

    src = Path(source)
    if src.is_dir():
        src = src / POLICY_FILE
    elif src.suffix != ".safetensors":  # a checkpoint: its run folder holds the policy (save_checkpoint:
        # the checkpoint's folder, or a service run's root above learner/)
        src = next((d / POLICY_FILE for d in (src.parent, src.parent.parent) if (d / POLICY_FILE).is_file()), src)
    if not src.is_file() or src.suffix != ".safetensors":
        raise FileNotFoundError(f"{source}: no {POLICY_FILE} (every checkpoint of a run writes one into its folder)")
    tensors, meta = load_policy(src)
    dtype = "float32"
    blob = save(tensors, metadata={"format": FORMAT})
    if len(blob) > max_bytes:
        dtype = "float16"
        tensors = {k: v.half() if v.is_floating_point() else v for k, v in tensors.items()}
        blob = save(tensors, metadata={"format": FORMAT})
    if len(blob) > max_bytes:
        raise ValueError(f"{src}: {len(blob)} bytes even in fp16, over the {max_bytes} allowed for a shipped policy")
    dest = Path(dest_dir)
    dest.mkdir(parents=True, exist_ok=True)
    meta = {**meta, "stored_dtype": dtype, "shipped_from": str(src)}
    atomic_write(dest / POLICY_FILE, lambda fh: fh.write(blob))
    atomic_write(dest / POLICY_META, lambda fh: fh.write((json.dumps(meta, indent=2) + "\n").encode()))
    return dest / POLICY_FILE


def default_policy() -> Path:
    """The policy `teamhoi eval` / `teamhoi play` run without --checkpoint: the shipped one;
    FileNotFoundError naming it and how to get one when it is absent."""
    if not SHIPPED_POLICY.is_file():
        raise FileNotFoundError(
            f"no --checkpoint given and no shipped policy at {SHIPPED_POLICY}: pass --checkpoint RUN_OR_FILE, "
            "or train one (`teamhoi bench mover-carry`) and ship it (`teamhoi bench mover-carry-report RUN --ship`)"
        )
    return SHIPPED_POLICY
