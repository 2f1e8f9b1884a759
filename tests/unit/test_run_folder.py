"""Run folders are never overwritten (issue 37, "Runs are lost"): the checkpoint index, the
choice of output folder, `runs/latest`, and `--resume` falling back past a damaged newest
checkpoint. The trainings themselves: tests/integration/test_runs_are_kept.py."""

from __future__ import annotations

import json
import multiprocessing as mp
import os

import pytest
import torch

from teamhoi.train import checkpoint as ckpt
from teamhoi.train.checkpoint_index import INDEX_NAME, RunFolderError, read_index, update_index
from teamhoi.train.run_folder import choose_output, point_latest, remove_replaced_run, resume_source, run_contents


def _save(run, it, kind="policy", keep=3):
    return ckpt.save_checkpoint(run, it, {"x": torch.tensor([it])}, keep=keep, kind=kind)


def _save_in_an_earlier_layout(folder, it):
    """A checkpoint file where an earlier layout's writer put it (the run root, learner/)."""
    return ckpt.atomic_torch_save({"x": torch.tensor([it]), "iteration": it}, folder / ckpt.checkpoint_name(it))


def test_index_lists_every_kind_relative_to_the_run(tmp_path):
    run = tmp_path / "run"
    _save(run, 1, "policy")
    _save(run, 2, "policy")
    _save(run, 2, "discriminator")
    update_index(run, mode="local", iterations=2, state="finished")
    doc = json.loads((run / INDEX_NAME).read_text())
    assert doc["format"] == "teamhoi-checkpoints" and doc["version"] == 2
    assert (doc["mode"], doc["iterations"], doc["state"]) == ("local", 2, "finished")
    assert [(c["kind"], c["iteration"], c["path"]) for c in doc["checkpoints"]] == [
        ("policy", 1, "policy/ckpt_00000001.pt"),
        ("policy", 2, "policy/ckpt_00000002.pt"),
        ("discriminator", 2, "discriminator/ckpt_00000002.pt"),
    ]
    # a moved run folder reads the same (paths are relative)
    moved = tmp_path / "moved"
    run.rename(moved)
    index = read_index(moved)
    assert index.newest("policy").path == moved / "policy" / "ckpt_00000002.pt" and index.kinds == [
        "policy",
        "discriminator",
    ]
    assert ckpt.newest_checkpoint(moved) == index.newest("policy")


def _hammer(run, kind, n):
    for it in range(1, n + 1):
        _save(run, it, kind, keep=2)


def test_two_processes_updating_one_index_lose_no_entry(tmp_path):
    """The learner and the discriminator processes of one run rewrite the index concurrently."""
    run = tmp_path / "run"
    run.mkdir()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_hammer, args=(run, kind, 12)) for kind in ("policy", "discriminator")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=300)
        assert p.exitcode == 0
    index = read_index(run)
    assert [(e.kind, e.iteration) for e in index.entries] == [
        ("policy", 11),
        ("policy", 12),
        ("discriminator", 11),
        ("discriminator", 12),
    ]


def test_a_foreign_index_is_one_line(tmp_path):
    (tmp_path / INDEX_NAME).write_text(json.dumps({"format": "teamhoi-checkpoints", "version": 99, "checkpoints": []}))
    with pytest.raises(
        RunFolderError, match=r"checkpoints.json: not a teamhoi-checkpoints index of version 1..2 \(version 99"
    ):
        read_index(tmp_path)


def test_an_explicit_output_holding_a_run_is_refused(tmp_path):
    run = tmp_path / "runs" / "smoke"
    _save(run, 2)
    (run / "config.yaml").write_text("seed: 0\n")
    with pytest.raises(RunFolderError) as e:
        choose_output(run, explicit=True, resume=False, force=False)
    assert str(e.value) == (
        f"--output {run} already holds a run (config.yaml, checkpoints.json, policy/ckpt_00000002.pt): "
        "pass --resume to continue it, --force to replace it, or choose another --output"
    )
    assert choose_output(run, explicit=True, resume=True, force=False).path == run
    with pytest.raises(RunFolderError, match="--resume and --force: choose one"):
        choose_output(run, explicit=True, resume=True, force=True)
    # an empty folder, or one without run files, holds no run
    (tmp_path / "empty").mkdir()
    assert choose_output(tmp_path / "empty", explicit=True, resume=False, force=False).path == tmp_path / "empty"
    with pytest.raises(RunFolderError, match="holds no run to continue"):
        choose_output(tmp_path / "empty", explicit=True, resume=True, force=False)


def test_default_output_is_numbered_resume_takes_the_newest_and_latest_follows(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    base = tmp_path / "runs" / "smoke"
    first = choose_output(base, explicit=False, resume=False, force=False)
    assert first.path == base and first.note is None
    _save(base, 1)
    second = choose_output(base, explicit=False, resume=False, force=False)
    assert second.path == tmp_path / "runs" / "smoke-2"
    assert second.note == f"output: {base} holds an earlier run; this run writes to {second.path}"
    _save(second.path, 1)
    assert choose_output(base, explicit=False, resume=False, force=False).path == tmp_path / "runs" / "smoke-3"
    assert choose_output(base, explicit=False, resume=True, force=False).path == second.path
    link = point_latest(second.path)
    assert link == tmp_path / "runs" / "latest" and os.readlink(link) == "smoke-2"
    point_latest(base)
    assert os.readlink(link) == "smoke" and (link / "policy" / "ckpt_00000001.pt").is_file()
    # never in the working directory itself, never over a real folder named latest
    assert point_latest(tmp_path / "here") is None
    (tmp_path / "other" / "latest").mkdir(parents=True)
    assert point_latest(tmp_path / "other" / "run") is None and (tmp_path / "other" / "latest").is_dir()


def test_force_deletes_the_run_but_never_the_working_directory(tmp_path, monkeypatch):
    run = tmp_path / "run"
    _save(run, 3)
    choice = choose_output(run, explicit=True, resume=False, force=True)
    assert choice.note.startswith(
        f"--force: removed the earlier run in {run} (checkpoints.json, policy/ckpt_00000003.pt"
    )
    assert choice.replace and run.exists()  # deciding deletes nothing (the checks come first)
    remove_replaced_run(choice)
    assert not run.exists()
    monkeypatch.chdir(tmp_path)
    _save(tmp_path, 1)
    with pytest.raises(RunFolderError, match="is the working directory"):
        choose_output(tmp_path, explicit=True, resume=False, force=True)
    assert (tmp_path / "policy" / "ckpt_00000001.pt").is_file()


@pytest.mark.parametrize("layout", ["this", "earlier"])
def test_resume_in_the_other_mode_is_refused(tmp_path, layout):
    """By the run's mode in its index, or by the folder an earlier layout's writer used (the
    trainers' run root, the learner service's learner/)."""
    sp, svc = tmp_path / "sp", tmp_path / "svc"
    if layout == "this":
        _save(sp, 1)
        _save(svc, 1)
        update_index(sp, mode="pipelined")
        update_index(svc, mode="cluster")
    else:
        sp.mkdir()
        (svc / "learner").mkdir(parents=True)
        _save_in_an_earlier_layout(sp, 1)
        _save_in_an_earlier_layout(svc / "learner", 1)
    with pytest.raises(RunFolderError, match="is a --single-process / --pipelined run"):
        resume_source(sp, service=True)
    with pytest.raises(RunFolderError, match="is a service run; resume it with --local or --cluster"):
        resume_source(svc, service=False)
    resume_source(sp, service=False)
    resume_source(svc, service=True)
    held = "policy/ckpt_00000001.pt" if layout == "this" else "learner/ckpt_00000001.pt"
    assert run_contents(svc)[-1] == held


def test_a_run_in_an_earlier_layout_is_refused_as_output_and_kept_when_continued(tmp_path):
    """An earlier trainer's run (one file per iteration at the run root, policy and
    discriminators together) is a run: a fresh `--output` there is refused; a continued run
    writes this layout beside it and deletes none of the old files, even past `keep`."""
    run = tmp_path / "old"
    run.mkdir()
    old = [_save_in_an_earlier_layout(run, it) for it in (1, 2)]
    with pytest.raises(RunFolderError) as e:
        choose_output(run, explicit=True, resume=False, force=False)
    assert str(e.value).startswith(f"--output {run} already holds a run (ckpt_00000002.pt (+1 older)): pass --resume")
    index = read_index(run) or ckpt.run_index(run)
    assert [(x.kind, x.iteration) for x in index.of_kind("discriminator")] == [
        ("discriminator", 1),
        ("discriminator", 2),
    ]
    for it in (3, 4, 5):
        _save(run, it, keep=1)
    assert all(p.is_file() for p in old)
    index = read_index(run)
    assert [(x.iteration, x.path) for x in index.of_kind("policy")] == [
        (1, old[0]),
        (2, old[1]),
        (5, run / "policy" / "ckpt_00000005.pt"),
    ]
    assert ckpt.newest_checkpoint(run).path == run / "policy" / "ckpt_00000005.pt"


@pytest.mark.parametrize("damage", ["truncated", "empty", "foreign"])
def test_resume_falls_back_past_a_damaged_newest_checkpoint(tmp_path, damage):
    _save(tmp_path, 1)
    newest = _save(tmp_path, 2)
    {
        "truncated": lambda: newest.write_bytes(newest.read_bytes()[:1000]),
        "empty": lambda: newest.write_bytes(b""),
        "foreign": lambda: torch.save({101: "not a checkpoint"}, newest),
    }[damage]()
    said = []
    entry, state = ckpt.load_newest(tmp_path, announce=said.append)
    assert entry.iteration == 1 and int(state["x"]) == 1
    assert (
        len(said) == 1
        and said[0].startswith(f"checkpoint {newest} (")
        and said[0].endswith(
            f"does not load; taking the newest that does: {tmp_path / 'policy' / 'ckpt_00000001.pt'} (iteration 1)"
        )
    )
    (tmp_path / "policy" / "ckpt_00000001.pt").write_bytes(b"")
    with pytest.raises(ckpt.CheckpointError, match=r"none of the 2 checkpoint\(s\) loads"):
        ckpt.load_newest(tmp_path, announce=said.append)
