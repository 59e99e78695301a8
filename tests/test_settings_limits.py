"""Settings that crashed (issue 37 point 9) and a settings file with a byte-order mark (37.18).

Every size, count and rate of ``training.config`` has an upper bound, stated in its flag's help;
a TOML file's nesting is measured on its bytes before tomllib (which recurses) parses it; and
all of it is refused before any data loads, naming the field and the range.
"""
from __future__ import annotations

import dataclasses
import resource
import subprocess
import sys
import time
import typing

import pytest

from conftest import REPO, run_cli
from dataset.core.errors import EXIT_REFUSED
from training import config as C

SECTIONS = (C.BEOConfig, C.HBEONetConfig, C.ObjectNetConfig, C.GroundingConfig, C.JointConfig,
            C.MonolithicConfig, C.EvalConfig, C.RunConfig)


def _numeric_fields():
    for cls in SECTIONS:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            hint = hints[f.name]
            inner = typing.get_args(hint)[0] if typing.get_origin(hint) is tuple else hint
            if inner in (int, float):
                yield cls, f


def test_37_9_every_size_and_rate_has_an_upper_bound_and_says_why():
    """Regression: hidden, batch sizes, learning rates, epochs, ... had no upper bound."""
    missing = [f"{cls.__name__}.{f.name}" for cls, f in _numeric_fields()
               if f.metadata.get("range", (None, None))[1] is None]
    assert missing == []
    unexplained = [f"{cls.__name__}.{f.name}" for cls, f in _numeric_fields()
                   if f.metadata["range"][1] not in (1.0, C.MAX_SEED, 0.5, 2.0)
                   and not f.metadata.get("why")]
    assert unexplained == []
    for preset in C.PRESETS:                                   # the presets stay inside
        C.resolve(preset)
    for path in (REPO / "experiments").glob("*.toml"):          # and every experiment
        C.resolve(toml=C.load_toml(path))


def test_37_9_the_help_states_each_bound():
    import argparse
    p = argparse.ArgumentParser()
    C.add_flags(p)
    text = " ".join(p.format_help().split())
    assert "<= 16,384: units of each branch's hidden layer" in text
    assert "> 0 and <= 1: Adam moves each weight" in text


@pytest.mark.parametrize("flags,message", [
    ({"joint": {"hidden": "10000000000"}}, "joint.hidden must be an integer >= 1 and <= 16,384, "
                                           "got 10000000000"),
    ({"joint": {"lr": "1e300"}}, "joint.lr must be a number > 0 and <= 1, got 1e+300"),
    ({"hbeonet": {"batch_size": "1000000"}}, "hbeonet.batch_size must be an integer >= 1 and "
                                             "<= 4,096"),
    ({"hbeonet": {"lr": "2"}}, "hbeonet.lr must be a number > 0 and <= 1"),
    ({"beo": {"n_components": "100000"}}, "beo.n_components must be an integer >= 1 and <= 2,000"),
    ({"joint": {"batch_size": "100000"}}, "joint.batch_size must be an integer >= 2 and <= 8,192"),
])
def test_37_9_sizes_and_rates_out_of_range_are_refused_by_name(flags, message):
    with pytest.raises(ValueError) as err:
        C.resolve(flags=flags)
    assert message in str(err.value)


def test_37_9_the_cli_refuses_before_any_data_loads(store):
    """``--joint.hidden 10000000000`` asked torch for 280 GB once the snapshot had loaded; now it
    is refused first (the store has no snapshot at all: the settings' message comes first)."""
    t = time.perf_counter()
    proc = run_cli("training.run", "--snapshot", "demo-v1", "--joint.hidden", "10000000000",
                   store=store)
    assert proc.returncode == EXIT_REFUSED, proc.stderr
    assert "joint.hidden must be an integer >= 1 and <= 16,384" in proc.stderr
    assert "Traceback" not in proc.stderr and time.perf_counter() - t < 60


DEEP = {"arrays": lambda: "a = " + "[" * 100_000 + "]" * 100_000,
        "inline-tables": lambda: "a = " + "{b = " * 100_000 + "1" + "}" * 100_000,
        "dotted-header": lambda: "[" + ".".join(["s"] * 100_000) + "]\nx = 1"}


@pytest.mark.parametrize("kind", sorted(DEEP))    # ids, not the 200 kB texts, name the tests
def test_37_9_a_toml_nested_100k_deep_is_refused_before_parsing(tmp_path, kind):
    """Regression: tomllib recursed into it and raised RecursionError. Run in a child process
    with a 2 GB address-space cap and a timeout, so a regression cannot take the machine."""
    path = tmp_path / "deep.toml"
    path.write_text(DEEP[kind]())
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30));"
            "from training import config as C\n"
            "try:\n    C.load_toml(sys.argv[1])\nexcept ValueError as e:\n    print(e)")
    proc = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                          text=True, timeout=60, cwd=REPO,
                          preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_CPU, (60, 60)))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "nests 100,000 deep" in proc.stdout or "nests 99,999 deep" in proc.stdout, proc.stdout
    assert f"at most {C.MAX_TOML_DEPTH} deep" in proc.stdout


def test_37_9_depth_counts_brackets_and_dotted_keys_not_strings():
    assert C.toml_depth('a = 1\n[joint]\nvariants = ["a", "b"]\n')[0] == 1
    assert C.toml_depth('a = [[1]]')[0] == 2
    assert C.toml_depth('[a.b.c]\nx = 1')[0] == 3
    assert C.toml_depth('x = "[[[[" # [[[[\ny = \'{{{{\'')[0] == 0
    assert C.toml_depth('x = """\n[[[[\n"""\n')[0] == 0
    assert C.toml_depth('lr = 1.5e-3\nv = [1.5, 2.5]')[0] == 1   # a number's dot is no key's
    ok = "a = " + "[" * C.MAX_TOML_DEPTH + "]" * C.MAX_TOML_DEPTH
    assert C.parse_toml(ok.encode(), "ok.toml")["a"]


def test_37_18_a_toml_file_with_a_utf8_bom_is_read(tmp_path):
    """Regression: a BOM (Windows editors write one) gave "Invalid statement (line 1, column 1)"."""
    path = tmp_path / "run.toml"
    path.write_bytes(b"\xef\xbb\xbf# about\n[joint]\nlr = 0.0003\n")
    assert C.load_toml(path) == {"joint": {"lr": 0.0003}}
    assert C.resolve(toml=C.load_toml(path)).joint.lr == 0.0003
    from evaluation.docs import load_experiments
    [study] = load_experiments(tmp_path)           # the page's text too: no BOM in its comment
    assert study.about == "about"


def _load_in_child(path, *extra: str) -> subprocess.CompletedProcess:
    """`C.load_toml(path)` in a child process under a 2 GB address-space cap, a CPU limit and a
    timeout; it prints the refusal's message, or "parsed"."""
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30));"
            "from training import config as C\n" + "\n".join(extra) + "\n"
            "try:\n    C.load_toml(sys.argv[1])\n    print('parsed')\n"
            "except ValueError as e:\n    print(e)")
    return subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                          text=True, timeout=60, cwd=REPO,
                          preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_CPU, (60, 60)))


QUOTE_BYPASS = {"basic-4": '"""a""""', "basic-5": '"""a"""""', "literal-4": "'''a''''",
                "literal-5": "'''a'''''"}


@pytest.mark.parametrize("kind", sorted(QUOTE_BYPASS))
def test_a_multiline_string_ending_in_extra_quotes_hides_no_brackets(tmp_path, kind):
    """Regression: the scan ended `\"\"\"a\"\"\"\"` at the first three quotes, so the fourth opened a
    fake string that hid what followed; 3,000 levels behind it gave RecursionError."""
    head = f"x = [{QUOTE_BYPASS[kind]}, "
    assert C.toml_depth(head + "[[[1]]]]")[0] == 4
    path = tmp_path / "deep.toml"
    path.write_text(head + "[" * 3000 + "]" * 3000 + "]")
    proc = _load_in_child(path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "nests 3,001 deep; settings nest at most 16 deep" in proc.stdout, proc.stdout
    ok = tmp_path / "ok.toml"                    # and such a string still reads as TOML does
    ok.write_text(head + "[1]]")
    assert C.load_toml(ok)["x"][0] == QUOTE_BYPASS[kind][3:-3]


def test_nesting_the_scan_misses_is_still_a_refusal(tmp_path):
    """Whatever nesting gets past the scan, tomllib's RecursionError is the same refusal (here
    the scan is made to see nothing: the parser's recursion is what is tested)."""
    path = tmp_path / "deep.toml"
    path.write_text("a = " + "[" * 3000 + "]" * 3000)
    proc = _load_in_child(path, "C.toml_depth = lambda text: (0, 1)")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "nests too deep to read; settings nest at most 16 deep" in proc.stdout, proc.stdout
    assert "Traceback" not in proc.stderr


def test_the_bypass_is_refused_by_training_run_with_exit_2(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text('x = ["""a"""", ' + "[" * 3000 + "]" * 3000 + "]")
    proc = subprocess.run(["prlimit", f"--as={3 << 30}", "--", sys.executable, "-m",
                           "training.run", "--config", str(path)], capture_output=True,
                          text=True, timeout=120, cwd=REPO)
    assert proc.returncode == EXIT_REFUSED, proc.stderr[-2000:]
    assert "nests 3,001 deep" in proc.stderr and "Traceback" not in proc.stderr
