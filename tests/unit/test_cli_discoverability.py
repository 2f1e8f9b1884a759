"""Issue 37, discoverability: `teamhoi --version`, `teamhoi config list`, every option's
default in `--help`, a top-level help that starts a user off."""

from __future__ import annotations

from importlib.metadata import version

import pytest

from teamhoi.cli import build_parser, main
from teamhoi.config import PRESETS


def _help(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv + ["--help"])
    assert e.value.code == 0
    return " ".join(capsys.readouterr().out.split())  # argparse wraps lines


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out.split()[:2] == ["teamhoi", version("teamhoi")] and len(out.splitlines()) == 1


def test_config_list_one_line_per_preset(capsys):
    assert main(["config", "list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == list(PRESETS)
    by_name = {line.split()[0]: line for line in lines}
    assert "humanoid, n=1..2, 1 table(s), 2 envs/group, 3 it, AMP on -- Humanoid, CPU-sized" in by_name["smoke"]
    assert (
        "n=2..8" in by_name["finetune"] and "n=4," in by_name["coohoi_star_4"] and "CooHOI*" in by_name["coohoi_star_4"]
    )
    assert "mover, n=2..6" in by_name["mover_formation"] and "AMP off" in by_name["mover_formation"]


def test_help_shows_defaults_once(capsys):
    train = _help(capsys, ["train"])
    assert "--preset PRESET config preset (`teamhoi config list`) (default: smoke)" in train
    assert "(default: None)" not in train and "(default: False)" not in train
    evaluate = _help(capsys, ["eval"])
    assert "(default 100; the paper uses 10,000)" in evaluate and "(default: 100)" not in evaluate
    assert "--seed SEED seed of the reset distribution and action noise (default: 0)" in evaluate
    show = _help(capsys, ["config", "show"])  # a command's own subcommands too
    assert "--format {yaml,json} output format (default: yaml)" in show


def test_top_level_help_is_for_users(capsys):
    top = _help(capsys, [])
    for text in (
        "teamhoi config list",
        "teamhoi train --single-process --preset smoke",
        "teamhoi play --checkpoint",
        "teamhoi train --curriculum paper",
        "--version",
        "--debug",
    ):
        assert text in top, text
    commands = [a for a in build_parser()._actions if a.dest == "command"][0].choices
    assert {"train", "eval", "play", "config", "status"} <= set(commands)


def test_mistyped_command_says_did_you_mean(capsys):
    assert main(["trian", "--preset", "smoke"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "teamhoi: unknown command 'trian'; did you mean train? commands: train, eval, play, status, "
        "config, motions, conformance, bench"
    )
    assert main(["--debug", "xyzzy"]) == 2
    assert "unknown command 'xyzzy'; commands: train," in capsys.readouterr().err
