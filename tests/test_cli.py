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


@pytest.mark.parametrize("flag, value", [("--lr", "0"), ("--lr", "-1e-3"), ("--kl-free", "-0.5")])
def test_train_world_model_refuses_bad_optimiser_settings(tmp_path, flag, value, capsys):
    from experiments import train_world_model

    with pytest.raises(SystemExit):
        train_world_model.main(["--preset", "smoke", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
                                flag, value])
    assert flag in capsys.readouterr().err and not (tmp_path / "o").exists()


_MJX_CHECK = """
import os, sys, warnings
os.environ.pop("PJRT_NPROC", None)
os.environ["XLA_FLAGS"] = ""
from unisafe_jax.cli import with_devices
from unisafe_jax.envs.blocks.cpu import configure_mjx_cpu
res = {}
quiet = lambda: res.update(configure_mjx_cpu(log=lambda m: None))
if sys.argv[1] == "setup":
    main = with_devices(setup=quiet)(lambda argv=None: None)
else:                                   # the bug this guards: settings applied inside main, after JAX started
    main = with_devices(lambda argv=None: quiet())
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    main([])
print(res["applied"], os.environ.get("PJRT_NPROC"), any("already started" in str(x.message) for x in w))
"""


@pytest.mark.parametrize("how, expected", [("setup", "True 1 False"), ("inside", "False None True")])
def test_mjx_cpu_settings_must_precede_the_backend(how, expected):
    """with_devices lists the devices, which starts JAX and freezes XLA_FLAGS / PJRT_NPROC: MJX's CPU
    settings applied through its ``setup`` take effect; applied inside ``main`` they cannot, and
    configure_mjx_cpu says so (MJX on the CPU then ran ~60x slower: 5.0 s vs 0.086 s per step)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _MJX_CHECK, how], capture_output=True, text=True, timeout=120,
                       env={k: v for k, v in __import__("os").environ.items() if k != "PJRT_NPROC"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == expected


def test_every_mjx_launcher_applies_the_cpu_settings_before_jax():
    """Each launcher that runs MJX sets configure_mjx_cpu as with_devices' setup (or before its first JAX
    call); a source check, since the settings cannot be observed once a backend runs."""
    root = Path(__file__).resolve().parents[1]
    for rel in ("experiments/blocks_dataset.py", "experiments/blocks_plucking.py", "experiments/block_foresight.py",
                "experiments/block_recovery.py",
                "experiments/blocks_replay.py",
                "experiments/blocks_train_policy.py", "benchmarks/bench_blocks_env.py",
                "benchmarks/bench_blocks_filter.py"):
        assert "@with_devices(setup=configure_mjx_cpu)" in (root / rel).read_text(), rel
    scaling = (root / "benchmarks/bench_scaling.py").read_text()
    assert scaling.index("configure_mjx_cpu()") < scaling.index("jax.device_count()")
    suite = (root / "benchmarks/suite.py").read_text()
    assert suite.index("configure_mjx_cpu()") < suite.index("\"device\": device_info()")
