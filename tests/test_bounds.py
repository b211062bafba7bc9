"""Every numeric command-line option has a documented bound, and its default lies within it."""

from __future__ import annotations

import argparse
import importlib
import math

import pytest

from uwbledger import cli
from uwbledger.bounds import BOUNDS, bound_of, option_problem


def _numeric_options():
    commands = list(cli.COMMANDS.items()) + [(f"bench {k}", v) for k, v in cli.BENCHES.items()]
    for name, (module, _) in commands:
        try:
            mod = importlib.import_module(module)
        except ImportError:  # pragma: no cover - an optional dependency missing fails its own tests
            continue
        parser = argparse.ArgumentParser(prog=name)
        mod.add_arguments(parser)
        yield from _walk(parser, name)


def _walk(parser: argparse.ArgumentParser, command: str):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for word, sub in action.choices.items():
                yield from _walk(sub, f"{command} {word}")
        elif action.type in (int, float):
            yield command, action


OPTIONS = list(_numeric_options())


def test_there_are_numeric_options_to_check():
    assert len(OPTIONS) >= 20


@pytest.mark.parametrize("command, action", OPTIONS, ids=[f"{c} {a.dest}" for c, a in OPTIONS])
def test_each_numeric_option_is_bounded_and_its_default_fits(command, action):
    assert bound_of(command, action.dest) is not None, f"{command} {action.option_strings} has no bound"
    assert option_problem(command, action.dest, action.option_strings[0], action.default) is None
    if action.const is not None:
        assert option_problem(command, action.dest, action.option_strings[0], action.const) is None


def test_out_of_range_values_are_one_line():
    assert option_problem("run", "duration", "--duration", 1e9) == \
        "--duration must be in (0, 86400] seconds, got 1000000000"
    assert "finite" in option_problem("run", "duration", "--duration", math.inf)
    assert "finite" in option_problem("run", "calibration_s", "--calibration-s", math.nan)
    assert option_problem("run", "seed", "--seed", 2**32 + 7) == "--seed must be in [0, 4294967295], got 4294967303"
    assert option_problem("run", "seed", "--seed", 2**32 - 1) is None
    assert option_problem("run", "calibration_s", "--calibration-s", 1e12).startswith("--calibration-s must be in")
    assert option_problem("x", "never_declared", "--never", 1) .endswith("add it to uwbledger.bounds.BOUNDS)")


def test_no_bound_is_left_unused():
    dests = {(c, a.dest) for c, a in OPTIONS}
    for command, dest in BOUNDS:
        assert any(d == dest and (command == "*" or c == command) for c, d in dests), (command, dest)
