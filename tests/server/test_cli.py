"""The CLI's refusals: bad arguments, files and output paths give exit code 2 and a message that names the
problem, before any long run starts (so nothing is lost after it)."""

from __future__ import annotations

import pytest

from server import bus, cli


def refused(capsys, argv: list[str]) -> str:
    """Run the CLI; it must return 2 (or argparse's exit 2); returns what it said on stderr."""
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse's refusals
        rc = e.code
    assert rc == 2, argv
    return capsys.readouterr().err


@pytest.fixture
def files(tmp_path):
    """A plain file to use as a 'folder', and door files: too narrow, not a table, not TOML, a wrong type."""
    (tmp_path / "afile").write_text("not a folder")
    (tmp_path / "narrow.toml").write_text("width = 0.3\n")
    (tmp_path / "int.toml").write_text("door = 3\n")
    (tmp_path / "syntax.toml").write_text("width = \n")
    (tmp_path / "type.toml").write_text("width = 'wide'\n")
    (tmp_path / "not.mcap").write_bytes(b"hello, this is no recording")
    return tmp_path


def test_door_mission_refuses_bad_outputs_and_options_before_it_runs(capsys, files):
    f = files
    assert "--sweep needs N >= 1" in refused(capsys, ["mission", "door", "--sweep", "0", "--report",
                                                      str(f / "s.json")])
    for flag in ("--plot", "--report", "--record"):
        err = refused(capsys, ["mission", "door", flag, str(f / "afile" / "x.png")])
        assert f"{flag} " in err and "cannot create the folder" in err
    assert "--snapshots" in refused(capsys, ["mission", "door", "--snapshots", str(f / "afile")])
    assert "cannot be used with --sweep" in refused(capsys, ["mission", "door", "--sweep", "2", "--plot", "x.png"])
    assert "give --sweep N too" in refused(capsys, ["mission", "door", "--seed", "3"])
    assert "--jobs needs at least 1 process" in refused(capsys, ["mission", "door", "--sweep", "2", "--jobs", "0",
                                                                 "--report", str(f / "s.json")])
    assert "--jobs is the number of processes of --sweep" in refused(capsys, ["mission", "door", "--jobs", "2"])
    assert "DoorParams.width = 0.3 is outside 0.5..2 m" in refused(capsys, ["mission", "door", "--door",
                                                                          str(f / "narrow.toml")])
    # an output that is also an input, or that cannot be opened although os.access says yes (root, /proc)
    (f / "d.toml").write_text("mass = 20.0\n")
    err = refused(capsys, ["mission", "door", "--door", str(f / "d.toml"), "--report", str(f / "d.toml")])
    assert "--report" in err and "is the same file as --door" in err and (f / "d.toml").read_text() == "mass = 20.0\n"
    assert "the same file as --report" in refused(capsys, ["mission", "door", "--report", str(f / "p"),
                                                           "--plot", str(f / "p")])
    assert "cannot be written" in refused(capsys, ["mission", "door", "--report", "/proc/quadmanip-x.json"])
    assert "must be a table" in refused(capsys, ["mission", "door", "--door", str(f / "int.toml")])
    err = refused(capsys, ["mission", "door", "--door", str(f / "syntax.toml")])
    assert "syntax.toml is not valid TOML" in err


def test_other_commands_refuse_bad_arguments_with_a_message(capsys, files):
    f = files
    assert "No such file" in refused(capsys, ["mission", "squat", "--door", str(f / "missing.toml")])
    assert "width must be a number" in refused(capsys, ["mission", "squat", "--door", str(f / "type.toml")])
    assert "cannot create the folder" in refused(capsys, ["mission", "squat", "--report", str(f / "afile" / "r.json")])
    assert "width must be a number" in refused(capsys, ["plan", "door", "--door", str(f / "type.toml")])
    assert "not supported" in refused(capsys, ["plan", "door", "--plot", str(f / "plan.txt")])
    assert "a speed must be within" in refused(capsys, ["sim", "--headless", "--speed", "0"])
    assert "a speed must be within" in refused(capsys, ["play", str(f / "not.mcap"), "--speed", "-1"])
    assert "robot name" in refused(capsys, ["sim", "--headless", "--robot", "a/b"])
    assert "a port must be within 1..65535" in refused(capsys, ["ui", "--port", "99999"])
    assert "is not an MCAP file" in refused(capsys, ["play", str(f / "not.mcap")])
    assert "give --verify too" in refused(capsys, ["play", str(f / "not.mcap"), "--tolerance", "1"])
    assert "give one of them" in refused(capsys, ["play", str(f / "not.mcap"), "--verify", "--export-viser",
                                                  str(f / "x.viser")])
    mission = f / "m.toml"
    mission.write_text("[[step]]\nwait = 0.05\n")
    err = refused(capsys, ["mission", str(mission), "--report", str(mission)])
    assert "is the same file as the mission file" in err and mission.read_text() == "[[step]]\nwait = 0.05\n"
    assert "the same file as --report" in refused(capsys, ["mission", str(mission), "--report", str(f / "o"),
                                                           "--record", str(f / "o")])
    assert "cannot be written" in refused(capsys, ["record", "-o", "/proc/quadmanip-x.mcap", "--duration", "1"])
    assert "--output" in refused(capsys, ["record", "--output", str(f / "afile" / "x.mcap")])
    assert "no benchmark named nosuch" in refused(capsys, ["bench", "--only", "nosuch"])
    assert "--duration must be a positive" in refused(capsys, ["sim", "--headless", "--duration", "nan"])
    assert "--duration must be a positive" in refused(capsys, ["record", "-o", str(f / "r.mcap"), "--duration", "-1"])
    assert "positive, finite number of seconds" in refused(capsys, ["bench", "--timeout", "-1"])
    bus_opt = ["--connect", "tcp/127.0.0.1:1"]
    assert "--sweep runs its random doors on embedded" in refused(capsys, ["mission", "door", *bus_opt, "--sweep", "2"])
    assert "the sim node has its own door" in refused(capsys, ["mission", "door", *bus_opt, "--door", "x.toml"])
    assert "--no-reset is for a mission on the bus" in refused(capsys, ["mission", "door", "--no-reset"])
    assert "--follow is for a mission on the bus" in refused(capsys, ["mission", "door", "--follow"])


def test_options_of_the_door_mission_are_named_as_ignored_for_other_missions(capsys, monkeypatch, tmp_path):
    """--seed (like --sweep, --jobs, --plot) means nothing to a file mission and --door nothing to a sim on the
    bus: the mission says it ignores them instead of ignoring them silently."""
    from server import mission

    door = tmp_path / "door.toml"
    door.write_text("width = 0.9\n")
    ran = []
    monkeypatch.setattr(mission, "_run_bus", lambda m, a: ran.append(m.name) or {"success": True, "failure": None})
    assert cli.main(["mission", "squat", "--seed", "3", "--connect", "tcp/127.0.0.1:1", "--door", str(door)]) == 0
    err = capsys.readouterr().err
    assert ran == ["squat"]
    assert "--seed belongs to the door mission; ignored for squat" in err
    assert "--door sets the door of an embedded sim; ignored on the bus" in err


def test_large_quaternions_are_normalised_not_taken_for_zero():
    cmd = bus.parse_command("keypoints", b'{"base": [{"t": 1.0, "position": [0, 0, 0.38], '
                                         b'"quaternion": [1e200, 0, 0, 1e200]}]}')
    assert cmd.base[0].quaternion == pytest.approx([2 ** -0.5, 0.0, 0.0, 2 ** -0.5])
