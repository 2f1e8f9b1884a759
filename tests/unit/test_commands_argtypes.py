"""argparse converters shared by `teamhoi bench env` and `teamhoi eval`."""

import argparse

import pytest

from teamhoi.commands.argtypes import positive_int, team_sizes


def test_team_sizes_parse_and_reject_out_of_range():
    assert team_sizes("2, 4,8,") == [2, 4, 8]
    for bad in ("", "0", "17", "2,x"):
        with pytest.raises(argparse.ArgumentTypeError, match="1..16"):
            team_sizes(bad)


def test_positive_int_names_the_rule():
    assert positive_int("3") == 3
    for bad in ("0", "-2", "abc"):
        with pytest.raises(argparse.ArgumentTypeError, match=">= 1"):
            positive_int(bad)
