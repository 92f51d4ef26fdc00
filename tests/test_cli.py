"""The shared command-line conventions (unisafe_jax.cli): --out that cannot be written, --devices."""

from pathlib import Path

import pytest

from unisafe_jax.cli import base_parser, ensure_out_dir, with_devices

READ_ONLY = Path("/sys")   # a directory nobody, root included, can create files in (sysfs)


def _writable(d: Path) -> bool:
    try:
        (d / ".unisafe-probe").touch()
    except OSError:
        return False
    (d / ".unisafe-probe").unlink()
    return True


needs_read_only = pytest.mark.skipif(not READ_ONLY.is_dir() or _writable(READ_ONLY),
                                     reason="no read-only directory on this machine")


def test_out_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "f"
    f.write_text("keep me")
    with pytest.raises(NotADirectoryError, match="exists and is not a directory"):
        ensure_out_dir(f)
    assert f.read_text() == "keep me"


@needs_read_only
def test_out_that_cannot_be_written_is_refused_before_any_work(tmp_path):
    with pytest.raises(PermissionError, match=r"--out /sys: cannot write there"):
        ensure_out_dir(READ_ONLY)
    with pytest.raises(PermissionError, match=r"--out /sys/unisafe_run: cannot write there"):
        ensure_out_dir(READ_ONLY / "unisafe_run")
    # a CLI checks --out before it reads its inputs: the missing --data is never reached
    from experiments import train_world_model
    with pytest.raises(PermissionError, match="cannot write there"):
        train_world_model.main(["--preset", "smoke", "--data", str(tmp_path / "missing"), "--out", "/sys/unisafe_run"])


def test_devices_flag_is_checked():
    seen = {}

    @with_devices
    def main(argv=None):
        p = base_parser("t")
        args = p.parse_args(argv)
        seen["devices"] = args.devices
        return "ran"

    assert main(["--out", "x", "--devices", "1"]) == "ran" and seen["devices"] == 1
    with pytest.raises(ValueError, match=r"--devices 0: this process sees \d+ device"):
        main(["--out", "x", "--devices", "0"])
