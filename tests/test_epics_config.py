"""piezod.epics.config and the CLI's checks of `piezod epics-ioc`'s arguments: hostile input
is refused before anything is served (no caproto needed)."""

from pathlib import Path

import pytest

from piezod.cli import main
from piezod.epics.config import (Axis, EpicsConfigError, axis_arg, check_axes,
                                 check_interfaces, check_prefix, load_file)


def test_an_axis_is_name_equals_runtime_dir():
    assert axis_arg("X=/run/pz-x") == Axis("X", Path("/run/pz-x"))
    for bad in ("X", "X=", "=/run/pz", "X.VAL=/run/pz", "X Y=/run/pz", "X$=/run/pz"):
        with pytest.raises(EpicsConfigError):
            axis_arg(bad)


def test_prefixes_interfaces_and_duplicates_are_checked():
    assert check_prefix("PZ:") == "PZ:"
    for bad in ("PZ.", "P Z", "PZ$"):
        with pytest.raises(EpicsConfigError):
            check_prefix(bad)
    assert check_interfaces(["127.0.0.1", "0.0.0.0"]) == ["127.0.0.1", "0.0.0.0"]
    for bad in (["localhost"], ["127.0.0.1:5064"], ["::1"], []):
        with pytest.raises(EpicsConfigError):
            check_interfaces(bad)
    with pytest.raises(EpicsConfigError, match="twice"):
        check_axes([Axis("X", Path("/a")), Axis("X", Path("/b"))], "PZ:")
    with pytest.raises(EpicsConfigError, match="at most"):
        check_axes([Axis("X" * 70, Path("/a"))], "PZ:")


def test_the_file(tmp_path):
    f = tmp_path / "ioc.toml"
    f.write_text('prefix = "PZ:"\ninterfaces = ["127.0.0.1"]\n'
                 '[[axis]]\nname = "X"\nruntime_dir = "/run/pz-x"\n'
                 '[[axis]]\nname = "Y"\nruntime_dir = "/run/pz-y"\n')
    assert load_file(f) == ("PZ:", ["127.0.0.1"],
                            [Axis("X", Path("/run/pz-x")), Axis("Y", Path("/run/pz-y"))])
    for text, what in (('port = 5064\n', "unknown keys"),
                       ('[[axis]]\nname = "X"\n', "exactly name and runtime_dir"),
                       ('[[axis]]\nname = "X.Y"\nruntime_dir = "/a"\n', "axis name"),
                       ('[[axis]]\nname = "X"\nruntime_dir = 3\n', "must be a string"),
                       ('prefix = 1\n', "prefix must be a string"),
                       ('interfaces = "127.0.0.1"\n', "list of addresses"),
                       ('[[axis]\n', "ioc.toml")):
        f.write_text(text)
        with pytest.raises(EpicsConfigError, match=what):
            load_file(f)


@pytest.mark.parametrize("argv, what", [
    (["--axis", "X.VAL=/tmp/x"], "axis name"),
    (["--prefix", "P Z"], "prefix"),
    (["--interfaces", "example.org"], "not an IPv4 address"),
    (["--axis", "X=/tmp/x", "--axis", "X=/tmp/y"], "twice"),
    (["--axis", "X=/tmp/x", "--runtime-dir", "/tmp/y"], "--runtime-dir is for the one"),
])
def test_the_command_refuses_bad_arguments_with_status_2(argv, what, capsys):
    assert main(["epics-ioc", *argv]) == 2
    assert what in capsys.readouterr().err
