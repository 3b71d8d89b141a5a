"""The command line's dispatch: every command has a handler, plug-in commands register
themselves, and a handler's result or ConfigError becomes the exit code."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from meshguard.common.config import ConfigError
from meshguard.services import cli


def leaves(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
           ) -> list[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every runnable (sub)command parser and its command words."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return [(path, parser)]
    return [leaf for name, child in subs[0].choices.items()
            for leaf in leaves(child, (*path, name))]


def test_every_command_has_its_handler() -> None:
    parser = cli.build_parser()
    found = {path: p.get_default("handler") for path, p in leaves(parser)}
    assert set(found) == {("sim",), ("router",), ("credentials", "init"), ("run", "plant"),
                          ("run", "daq"), ("run", "allocator"), ("run", "controller"),
                          ("run", "monitor"), ("run", "dashboard"), ("run", "exporter"),
                          ("up",), ("status",), ("alerts",), ("echo",), ("notify",),
                          ("record",), ("export",), ("baseline", "learn"), ("figures",)}
    assert found[("sim",)] is cli.cmd_sim and found[("run", "monitor")] is cli.run_monitor
    assert found[("run", "plant")] is cli.run_plant and found[("up",)] is cli.cmd_up
    # the two read-only web services share one runner; every other command has its own
    assert found[("run", "dashboard")] is found[("run", "exporter")] is cli.run_web
    handlers = {path: h for path, h in found.items() if h is not cli.run_web}
    assert len(set(handlers.values())) == len(handlers)


def test_every_command_that_connects_takes_a_credential_directory() -> None:
    parser = cli.build_parser()
    for words in (["run", "plant"], ["run", "allocator"], ["run", "controller"],
                  ["run", "monitor"], ["run", "dashboard"], ["run", "exporter"], ["up"],
                  ["status"], ["alerts"], ["echo", "sensor/accel"], ["router"],
                  ["record", "--out", "x.mcap"], ["notify", "--url", "http://127.0.0.1:1/"],
                  ["run", "daq", "--source", "csv:x.csv"]):
        args = parser.parse_args([*words, "--credentials", "some/dir"])
        assert args.credentials == Path("some/dir"), words


def test_a_plug_in_command_registers_itself_and_its_exit_code_is_returned(
        monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[argparse.Namespace] = []

    def handler(args: argparse.Namespace) -> int:
        calls.append(args)
        if args.fail == "config":
            raise ConfigError("figures.dpi = -1: allowed range is [1, 1000]")
        return 1 if args.fail == "runtime" else 0

    def register(sub: cli.Subparsers) -> None:
        p = sub.add_parser("plugin-demo", help="a plug-in command for this test")
        p.add_argument("--fail", choices=("no", "runtime", "config"), default="no")
        p.set_defaults(handler=handler)

    monkeypatch.setattr(cli, "COMMANDS", [*cli.COMMANDS, register])
    assert cli.main(["plugin-demo"]) == 0 and calls[-1].command == "plugin-demo"
    assert cli.main(["plugin-demo", "--fail", "runtime"]) == 1
    assert cli.main(["plugin-demo", "--fail", "config"]) == 2
    assert len(calls) == 3


def test_a_config_error_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["sim", "--revs", "0"]) == 2
    err = capsys.readouterr().err
    assert err == "meshguard sim: error: --revs = 0: allowed range is [1, 1000000000]\n"


def test_a_bad_stiffness_table_is_a_config_error(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    table = tmp_path / "k.txt"
    table.write_text("0 1e8\n")  # one row
    config = tmp_path / "rig.toml"
    config.write_text(f'[plant]\nscenario = "table"\n[stiffness]\ntable_file = "{table}"\n')
    assert cli.main(["sim", "--config", str(config), "--revs", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("meshguard sim: error: plant.scenario = 'table': stiffness table")
    assert "need ≥ 2 rows" in err and err.count("\n") == 1
