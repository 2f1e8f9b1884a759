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


def _save(folder, it, kind="trainer", keep=3):
    return ckpt.save_checkpoint(folder, it, {"x": torch.tensor([it])}, keep=keep, kind=kind)


def test_index_lists_every_kind_relative_to_the_run(tmp_path):
    run = tmp_path / "run"
    _save(run / "learner", 1, "learner")
    _save(run / "learner", 2, "learner")
    _save(run / "discriminator", 2, "discriminator")
    update_index(run, mode="local", iterations=2, state="finished")
    doc = json.loads((run / INDEX_NAME).read_text())
    assert doc["format"] == "teamhoi-checkpoints" and doc["version"] == 1
    assert (doc["mode"], doc["iterations"], doc["state"]) == ("local", 2, "finished")
    assert [(c["kind"], c["iteration"], c["path"]) for c in doc["checkpoints"]] == [
        ("learner", 1, "learner/ckpt_00000001.pt"),
        ("learner", 2, "learner/ckpt_00000002.pt"),
        ("discriminator", 2, "discriminator/ckpt_00000002.pt"),
    ]
    # a moved run folder reads the same (paths are relative)
    moved = tmp_path / "moved"
    run.rename(moved)
    index = read_index(moved)
    assert index.newest("learner").path == moved / "learner" / "ckpt_00000002.pt" and index.kinds == [
        "learner",
        "discriminator",
    ]


def _hammer(run, kind, n):
    for it in range(1, n + 1):
        _save(run if kind == "trainer" else run / kind, it, kind, keep=2)


def test_two_processes_updating_one_index_lose_no_entry(tmp_path):
    """The learner and the discriminator processes of one run rewrite the index concurrently."""
    run = tmp_path / "run"
    run.mkdir()
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_hammer, args=(run, kind, 12)) for kind in ("learner", "discriminator")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=300)
        assert p.exitcode == 0
    index = read_index(run)
    assert [(e.kind, e.iteration) for e in index.entries] == [
        ("learner", 11),
        ("learner", 12),
        ("discriminator", 11),
        ("discriminator", 12),
    ]


def test_a_foreign_index_is_one_line(tmp_path):
    (tmp_path / INDEX_NAME).write_text(json.dumps({"format": "teamhoi-checkpoints", "version": 99, "checkpoints": []}))
    with pytest.raises(RunFolderError, match=r"checkpoints.json: not a teamhoi-checkpoints v1 index \(version 99"):
        read_index(tmp_path)


def test_an_explicit_output_holding_a_run_is_refused(tmp_path):
    run = tmp_path / "runs" / "smoke"
    _save(run, 2)
    (run / "config.yaml").write_text("seed: 0\n")
    with pytest.raises(RunFolderError) as e:
        choose_output(run, explicit=True, resume=False, force=False)
    assert str(e.value) == (
        f"--output {run} already holds a run (config.yaml, checkpoints.json, ckpt_00000002.pt): "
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
    assert os.readlink(link) == "smoke" and (link / "ckpt_00000001.pt").is_file()
    # never in the working directory itself, never over a real folder named latest
    assert point_latest(tmp_path / "here") is None
    (tmp_path / "other" / "latest").mkdir(parents=True)
    assert point_latest(tmp_path / "other" / "run") is None and (tmp_path / "other" / "latest").is_dir()


def test_force_deletes_the_run_but_never_the_working_directory(tmp_path, monkeypatch):
    run = tmp_path / "run"
    _save(run, 3)
    choice = choose_output(run, explicit=True, resume=False, force=True)
    assert choice.note.startswith(f"--force: removed the earlier run in {run} (checkpoints.json, ckpt_00000003.pt")
    assert choice.replace and run.exists()  # deciding deletes nothing (the checks come first)
    remove_replaced_run(choice)
    assert not run.exists()
    monkeypatch.chdir(tmp_path)
    _save(tmp_path, 1)
    with pytest.raises(RunFolderError, match="is the working directory"):
        choose_output(tmp_path, explicit=True, resume=False, force=True)
    assert (tmp_path / "ckpt_00000001.pt").is_file()


def test_resume_in_the_other_mode_is_refused(tmp_path):
    _save(tmp_path / "sp", 1)
    _save(tmp_path / "svc" / "learner", 1, "learner")
    with pytest.raises(RunFolderError, match="is a --single-process / --pipelined run"):
        resume_source(tmp_path / "sp", service=True)
    with pytest.raises(RunFolderError, match="is a service run .*resume it with --local or --cluster"):
        resume_source(tmp_path / "svc", service=False)
    resume_source(tmp_path / "sp", service=False)
    resume_source(tmp_path / "svc", service=True)
    assert run_contents(tmp_path / "svc") == ["checkpoints.json", "learner/ckpt_00000001.pt"]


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
            f"does not load; taking the newest that does: {tmp_path / 'ckpt_00000001.pt'} (iteration 1)"
        )
    )
    (tmp_path / "ckpt_00000001.pt").write_bytes(b"")
    with pytest.raises(ckpt.CheckpointError, match=r"none of the 2 checkpoint\(s\) loads"):
        ckpt.load_newest(tmp_path, announce=said.append)
