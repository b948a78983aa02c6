"""The `jgrasp` command: usage, and user errors reported as one line without a traceback."""

import ast
import inspect
import os
import re
import subprocess
import sys
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "jgrasp.app.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_unknown_command_prints_usage():
    out = _cli("frobnicate")
    assert out.returncode == 2
    assert "Commands:" in out.stdout
    out = _cli("trian")
    assert out.returncode == 2 and "unknown command 'trian' (did you mean 'train'?)" in out.stderr


def test_eval_without_checkpoint_is_one_clear_line(tmp_path):
    out = _cli("eval", "--config=experiments/tiny.py", f"--config.workdir={tmp_path / 'run'}")
    assert out.returncode == 2
    assert "no checkpoint under" in out.stderr and "make train EXP=tiny" in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    # -v shows where it came from.
    out = _cli("eval", "--config=experiments/tiny.py", f"--config.workdir={tmp_path / 'run'}", "-v")
    assert (
        out.returncode != 0
        and "Traceback" in out.stderr
        and "FileNotFoundError: no checkpoint" in out.stderr
    )


def test_missing_config_file_and_unknown_field_are_one_line():
    out = _cli("train", "--config=experiments/doesnotexist.py")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip() == (
        "jgrasp train: error: experiments/doesnotexist.py: no such config file; "
        "experiments in experiments/: cpu_long, paper, quickstart, tiny"
    )
    out = _cli("train", "--config=experiments/tiny.py", "--config.model.nonexistent=1")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "--config.model.nonexistent: config.model has no field 'nonexistent'" in out.stderr
    out = _cli("train", "--config=experiments/tiny.py", "--config.optim.lrr=1")
    assert "config.optim has no field 'lrr' (closest: config.optim.lr)" in out.stderr


def test_out_of_range_config_is_one_line_before_anything_is_built(tmp_path):
    workdir = tmp_path / "run"
    out = _cli(
        "train",
        "--config=experiments/tiny.py",
        "--config.data.image_size=100",
        f"--config.workdir={workdir}",
        f"--config.data.root={tmp_path / 'data'}",
    )
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip() == (
        "jgrasp train: error: config.data.image_size = 100: must be a positive multiple "
        "of 32 (the coarsest feature stride)"
    )
    assert (
        not workdir.exists() and not (tmp_path / "data").exists()
    )  # no data generated, no run started


def test_user_errors_exit_2_and_bugs_keep_their_traceback(monkeypatch, capsys):
    from jgrasp.app import cli
    from jgrasp.core.errors import ConfigError

    def config_error(command):
        raise ConfigError("config.x = 1: must be 2")

    monkeypatch.setattr(cli, "_run", config_error)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["jgrasp", "model-info", "--config=experiments/tiny.py"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == "jgrasp model-info: error: config.x = 1: must be 2\n"

    def bug(command):
        raise KeyError("a programming error")

    monkeypatch.setattr(cli, "_run", bug)
    with pytest.raises(KeyError, match="a programming error"):
        cli.main(["jgrasp", "model-info", "--config=experiments/tiny.py"])


def test_help_lists_every_command_in_plain_text():
    from jgrasp.app import cli

    out = _cli("--help")
    assert out.returncode == 0 and out.stderr == ""
    for name, command in cli.COMMANDS.items():
        assert re.search(
            rf"^  {re.escape(name)} +{re.escape(command.summary)}$", out.stdout, re.M
        ), name
    assert "jgrasp COMMAND --help" in out.stdout
    assert "``" not in out.stdout and ":class:" not in out.stdout  # no reStructuredText
    assert _cli("help").stdout == out.stdout
    bare = _cli()
    assert bare.returncode == 2 and bare.stdout == out.stdout


def test_command_help_shows_what_it_does_and_only_its_flags():
    out = _cli("train", "--config=experiments/quickstart.py", "--help")
    assert out.returncode == 0 and out.stderr == ""
    assert out.stdout.startswith("usage: jgrasp train --config=experiments/NAME.py")
    assert "  --config " in out.stdout and "--onnx" not in out.stdout and "--ckpt" not in out.stdout
    assert "Try --helpfull" not in out.stdout  # absl's help did not run
    assert "\nExample:\n  jgrasp train --config=experiments/quickstart.py" in out.stdout
    predict = _cli("help", "predict")
    assert predict.returncode == 0
    flags_listed = set(re.findall(r"^  (--\w+) ", predict.stdout, re.M))
    assert flags_listed == {
        "--config",
        "--ckpt",
        "--onnx",
        "--input",
        "--split",
        "--threads",
        "--out",
    }
    assert "(default <config.workdir>/predict)" in predict.stdout
    # Help comes before the config is checked: a wrong --config does not hide it.
    out = _cli("eval", "--config=experiments/doesnotexist.py", "-h")
    assert (
        out.returncode == 0
        and "--compare" in out.stdout
        and "Give it once per value." in out.stdout
    )


def test_help_table_lists_the_flags_each_command_reads():
    """COMMANDS[name].flags must be the flags _run hands that command (--config: all but sweep)."""
    from absl import flags

    from jgrasp.app import cli

    holders = {
        name: value.name for name, value in vars(cli).items() if isinstance(value, flags.FlagHolder)
    }
    read = {}
    for node in ast.walk(ast.parse(textwrap.dedent(inspect.getsource(cli._run)))):
        if (
            isinstance(node, ast.If)
            and isinstance(node.test, ast.Compare)
            and getattr(node.test.left, "id", None) == "command"
        ):
            read[node.test.comparators[0].value] = {
                holders[n.value.id]
                for statement in node.body
                for n in ast.walk(statement)
                if isinstance(n, ast.Attribute)
                and n.attr == "value"
                and getattr(n.value, "id", None) in holders
            }
    assert set(read) == set(cli.COMMANDS)
    for name, command in cli.COMMANDS.items():
        assert set(command.flags) == read[name] | ({"config"} if name != "sweep" else set()), name


def _config_rows(stdout):
    """{dotted path: (value, source)} of ``jgrasp config``'s field lines."""
    rows = {}
    for line in stdout.splitlines():
        match = re.fullmatch(r"(\S+) +(.+?) +(default|experiment|command line)", line)
        if match:
            rows[match[1]] = (match[2], match[3])
    return rows


def test_config_prints_every_field_and_where_it_was_set():
    from experiments import quickstart

    def leaves(config, prefix=""):
        for key, value in config.items():
            yield from (
                leaves(value, f"{prefix}{key}.") if hasattr(value, "items") else [prefix + key]
            )

    out = _cli("config", "--config=experiments/quickstart.py")
    assert out.returncode == 0, out.stderr
    rows = _config_rows(out.stdout)
    assert set(rows) == set(leaves(quickstart.get_config()))
    assert rows["optim.lr"] == ("0.002", "experiment")  # quickstart's own learning rate
    assert rows["optim.b1"] == ("0.9", "default")
    assert rows["workdir"] == ("'runs/quickstart'", "default")  # base_config('quickstart') has it
    assert re.search(r"^optim\.lr +0\.002 +experiment$", out.stdout, re.M)
    assert (
        out.stdout.index("[optim]") < out.stdout.index("optim.lr ") < out.stdout.index("[scenes]")
    )
    field_lines = [line for line in out.stdout.splitlines() if line.split(" ", 1)[0] in rows]
    assert len({line.rindex(rows[line.split()[0]][1]) for line in field_lines}) == 1  # aligned

    out = _cli(
        "config", "--config=experiments/quickstart.py", "--config.optim.lr=3e-4", "--config.seed=3"
    )
    assert out.returncode == 0, out.stderr
    rows = _config_rows(out.stdout)
    assert rows["optim.lr"] == ("0.0003", "command line") and rows["seed"] == ("3", "command line")
    assert rows["optim.warmup_steps"] == ("20", "experiment")
    counts = {s: sum(source == s for _, source in rows.values()) for s in ("default", "experiment")}
    assert out.stdout.splitlines()[0] == (
        f"experiments/quickstart.py: {len(rows)} fields ({counts['default']} "
        f"default, {counts['experiment']} experiment, 2 command line)"
    )


def test_config_and_sweep_without_their_file_are_one_line():
    out = _cli("config")
    assert out.returncode == 2 and out.stderr.strip() == (
        "jgrasp config: error: --config=experiments/NAME.py is required (jgrasp config --help)"
    )
    out = _cli("sweep")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.startswith("jgrasp sweep: error: --sweep=NAME is required")


def test_unknown_command_exits_2_with_the_list_and_a_suggestion():
    out = _cli("modelinfo", "--config=experiments/tiny.py")
    assert out.returncode == 2
    assert (
        out.stderr.strip()
        == "jgrasp: error: unknown command 'modelinfo' (did you mean 'model-info'?)"
    )
    assert "  model-info " in out.stdout and "  system-report " in out.stdout
    out = _cli("help", "evl")
    assert out.returncode == 2 and "unknown command 'evl' (did you mean 'eval'?)" in out.stderr
    out = _cli("--config=experiments/tiny.py", "train")
    assert out.returncode == 2 and "no command: it comes first" in out.stderr


_TUNABLES_PROBE = textwrap.dedent(
    """
    import atexit, os, sys
    atexit.register(lambda: print("GLIBC_TUNABLES", os.environ.get("GLIBC_TUNABLES")))
    sys.argv = ["jgrasp", "config", "--config=experiments/tiny.py"]
    from jgrasp.app import cli
    cli.entry()
    """
)


def test_the_command_restarts_itself_with_huge_pages():
    """Started without glibc's huge-page tunable (not through make), the command replaces its
    process by one with it, once: the exit hook of the first process never runs."""
    from jgrasp.runtime import huge_pages

    if huge_pages.thp_mode() != "madvise" or not huge_pages.glibc_has_tunable():
        pytest.skip(f"needs glibc >= 2.35 and THP madvise (here: {huge_pages.thp_mode()})")
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    env.pop("JGRASP_HUGE_PAGES_RESTARTED", None)
    out = subprocess.run(
        [sys.executable, "-c", _TUNABLES_PROBE],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = [line for line in out.stdout.splitlines() if line.startswith("GLIBC_TUNABLES")]
    assert lines == ["GLIBC_TUNABLES glibc.malloc.hugetlb=1"]
