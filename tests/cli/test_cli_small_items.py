"""Smaller CLI messages (issue 14 point 11): which "gmv" `procedure run gmv` runs, and
chaos errors that name the address. No server needed."""

from __future__ import annotations

import socket

from cli_fixtures import run_cli

from marmctl.cli.exit_codes import ExitCode


def test_procedure_list_says_which_gmv_runs() -> None:
    r = run_cli(None, "--json", "procedure", "list")
    assert r.code == 0, r.err
    rows = {row["source"]: row for row in r.json()}
    builtin = rows["built-in"]
    (scripted,) = [row for src, row in rows.items() if src.endswith("procedures/gmv.yaml")]
    assert builtin["name"] == "gmv" and builtin["shadowed_by"] is None
    assert scripted["name"] == scripted["source"]  # run by its path
    assert scripted["shadowed_by"] == "built-in gmv"
    assert [row["name"] for row in r.json()].count("gmv") == 1
    r = run_cli(None, "procedure", "list")
    assert r.code == 0, r.err
    assert (f"`procedure run gmv` runs the built-in gmv; {scripted['source']} runs by its "
            "path") in r.out


def test_chaos_errors_name_the_address() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        r = run_cli(None, "chaos", "--listen", str(port), "--upstream", "127.0.0.1:9",
                    "--duration-s", "0.1")
    assert r.code == ExitCode.ERROR
    assert r.err.strip() == f"marmctl: cannot listen on 127.0.0.1:{port}: Address already in use"
    r = run_cli(None, "chaos", "--listen", "0", "--upstream", "no-such-host.invalid:9",
                "--duration-s", "0.1")
    assert r.code == ExitCode.ERROR
    assert "cannot resolve the upstream host 'no-such-host.invalid'" in r.err, r.err
