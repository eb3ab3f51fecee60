"""The `curvvae` command line, composed in services/system/cli.py: the library's commands beside the system's;
every command the docs show parses; `curvvae query` asks a real model server."""

from __future__ import annotations

import argparse
import glob
import json
import re
import shlex
import shutil
from pathlib import Path

import pytest

import curvvae
from curvvae.cli import add_library_commands
from services.system.cli import add_system_commands, build_parser, main
from services.system.stack import free_offset
from tests.services.runtime.helpers import REPO, free_port, isolated_flags, spawn

DOCS = ["README.md", *sorted(glob.glob("docs/*.md", root_dir=REPO)), *sorted(glob.glob("services/*/README.md",
                                                                                         root_dir=REPO))]


def _commands(register) -> set[str]:
    sub = argparse.ArgumentParser().add_subparsers()
    register(sub)
    return set(sub.choices)


def test_the_command_line_has_the_librarys_commands_and_the_systems():
    library, system = _commands(add_library_commands), _commands(add_system_commands)
    assert {"data", "train", "evaluate", "pipeline", "plot", "analyse", "latent-search", "sweep", "import"} == library
    assert {"up", "send", "demo", "query", "trials", "recordings", "replay"} == system
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(sub.choices) == library | system


# `curvvae` where a shell runs it: at the line's start, after && ; do time, or in "(or: curvvae ...)"
PROGRAM = re.compile(r"(?:^\s*|&&\s*|;\s*|\bdo\s+|\btime\s+(?:-v\s+)?|\(or:\s*)(?:\S*/)?curvvae ([^#;)]*)")


def _documented() -> list[tuple[str, str]]:
    """(where, argv after `curvvae`) of every `curvvae ...` line in the docs' code blocks."""
    out = []
    for doc in DOCS:
        fenced, lines = False, (REPO / doc).read_text().splitlines()
        for n, line in enumerate(lines, 1):
            if line.lstrip().startswith("```"):
                fenced = not fenced
                continue
            while line.endswith("\\") and n < len(lines):  # a command continued on the next line
                line, n = line[:-1] + lines[n], n + 1
            m = PROGRAM.search(line) if fenced else None
            if m:
                out.append((f"{doc}:{n}", m.group(1).replace("$m", "curvvae")))
    return out


def test_the_docs_show_commands():
    assert len(_documented()) > 30


@pytest.mark.parametrize("where, command", _documented(), ids=lambda v: v if ":" in v else "")
def test_every_documented_command_parses(where, command, capsys):
    words = shlex.split(command)
    try:
        build_parser().parse_args(words)
    except SystemExit:
        pytest.fail(f"{where}: `curvvae {command}` does not parse: {capsys.readouterr().err.strip()}")


def test_query_asks_the_model_server_and_summarises_its_trajectory(tmp_path, capsys):
    shutil.copytree(Path(curvvae.__file__).parent / "default_models" / "curvvae", tmp_path / "curvvae")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    server = spawn("services.model_server.main", *isolated_flags(listen=[endpoint]), "--models-dir", str(tmp_path))
    try:
        code = main(["query", "0", "-1.2", "0.1", "--connect", endpoint, "--timeout", "60", "--json"])
    finally:
        server.kill()
        server.wait(timeout=10)
    out = capsys.readouterr().out
    assert code == 0, out
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["model"] == "curvvae" and summary["waypoints"] == 64 and summary["duration_s"] == pytest.approx(6.4)
    assert 0 < summary["start_tilt_deg"] < 90 and summary["path_length_mm"] > 10
    assert "start tilt" in out and "path length" in out


def test_query_without_a_server_names_where_it_looked_and_what_to_try(capsys):
    offset = free_offset()
    code = main(["query", "0", "0", "0", "--port-offset", str(offset), "--timeout", "0.5"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert (f"no model server answered on curvvae/model/curvvae/trajectory within 0.5 s at tcp/127.0.0.1:"
            f"{7451 + offset} (the embedded mesh of `curvvae up`, port offset {offset})") in err
    assert "--port-offset N" in err and "--connect tcp/<router>:7447" in err and "--zenoh-credentials-file" in err


def test_query_to_an_endpoint_with_nothing_there_says_which_and_names_the_login(capsys):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    code = main(["query", "0", "0", "0", "--connect", endpoint, "--timeout", "0.5"])
    err = capsys.readouterr().err
    assert code == 1 and f"connect ['{endpoint}']" in err, err
    assert "Is the router up at that address" in err and "credentials" in err


def test_query_refuses_a_bad_request_before_asking(capsys):
    code = main(["query", "0", "0", "0", "--waypoints", "1"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and "n_waypoints" in err


def test_send_with_no_planner_subscribed_puts_nothing_and_exits_1(capsys):
    offset = free_offset()
    code = main(["send", "0", "-1.2", "0.1", "--port-offset", str(offset), "--json"])
    captured = capsys.readouterr()
    assert code == 1
    assert f"no planner subscribed to fork/latent within 5 s at tcp/127.0.0.1:{7452 + offset}" in captured.err
    assert "Nothing was put." in captured.err and "put on fork/latent" not in captured.out
    assert json.loads(captured.out.splitlines()[-1])["ok"] is False


def test_send_baseline_puts_on_fork_baseline_and_refuses_a_latent_beside_it(capsys):
    offset = free_offset()
    code = main(["send", "--baseline", "baseline-75", "--port-offset", str(offset), "--json"])
    captured = capsys.readouterr()
    assert code == 1 and f"no planner subscribed to fork/baseline within 5 s at tcp/127.0.0.1:{7452 + offset}" \
        in captured.err
    assert "Nothing was put." in captured.err and "put on" not in captured.out
    for argv, words in ((["0", "1", "--baseline", "baseline-75"], "not both"), ([], "or --baseline NAME"),
                        (["--baseline", "baseline-45", "--model", "pca"], "a baseline has none")):
        assert main(["send", *argv, "--port-offset", str(offset)]) == 2
        assert words in capsys.readouterr().err


def test_what_send_puts_for_a_baseline_is_what_the_planner_parses():
    from curvvae_proto import BaselineCommand, parse_baseline_command
    from services.system.send import baseline_text

    assert baseline_text("baseline-75") == "baseline-75"
    for text, want in (
            (baseline_text("baseline-75"), BaselineCommand(baseline="baseline-75")),
            (baseline_text("baseline-45", 4.8, "c-1"), BaselineCommand(baseline="baseline-45", duration_s=4.8,
                                                                     command_id="c-1")),
            (baseline_text("baseline-45", None, "c-2", True), BaselineCommand(baseline="baseline-45", command_id="c-2",
                                                                            fastest=True))):
        assert parse_baseline_command(text.encode(), "zenoh/bytes") == want


def test_every_command_but_up_takes_json_as_the_readme_says():
    def leaves(parser, name=""):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            return [(name.strip(), parser)]
        return [leaf for n, p in subs[0].choices.items() for leaf in leaves(p, f"{name} {n}")]

    without = sorted(n for n, p in leaves(build_parser()) if not any("--json" in a.option_strings for a in p._actions))
    assert without == ["up"]
    assert "Every command but `up` takes `--json`" in (REPO / "README.md").read_text()


def test_every_client_command_takes_the_same_options_to_reach_a_stack():
    from services.runtime.client import CLIENT_SETTINGS

    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    helps = {}
    for command in ("send", "query", "latent-search"):
        actions = {o: a.help for a in sub.choices[command]._actions for o in a.option_strings}
        for flag in ("--port-offset", "--connect", "--zenoh-config-file", "--zenoh-credentials-file",
                     "--zenoh-tls-cert", "--zenoh-tls-key", "--zenoh-tls-root-ca", "--zenoh-tls-mtls"):
            helps.setdefault(flag, set()).add(actions[flag])
    assert all(len(h) == 1 for h in helps.values())  # one declaration each
    assert len(CLIENT_SETTINGS) == len(helps)
