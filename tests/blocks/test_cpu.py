"""configure_mjx_cpu sets the two CPU settings MJX needs and keeps what the user set; once JAX has
started it changes nothing and warns (the order through with_devices: tests/test_cli.py)."""

import pytest
from jax._src import xla_bridge

from unisafe_jax.envs.blocks.cpu import FUSION_FLAG, configure_mjx_cpu


@pytest.fixture
def fresh(monkeypatch):
    """As in a process where no JAX backend has started yet (this test process has one)."""
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)


def test_sets_missing_settings(monkeypatch, fresh):
    monkeypatch.delenv("PJRT_NPROC", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    msgs = []
    got = configure_mjx_cpu(log=msgs.append)
    assert got["PJRT_NPROC"] == "1" and got["applied"]
    assert got["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {FUSION_FLAG}"
    assert msgs and "PJRT_NPROC=1" in msgs[0]


def test_fusion_flag_left_out_where_jaxlib_does_not_know_it(monkeypatch, fresh):
    """jaxlib 0.11.2 (CUDA) aborts on the unknown flag: from 0.11 on only PJRT_NPROC is set."""
    import unisafe_jax.envs.blocks.cpu as cpu

    monkeypatch.delenv("PJRT_NPROC", raising=False)
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr(cpu, "_jaxlib_version", lambda: (0, 11, 2))
    msgs = []
    got = configure_mjx_cpu(log=msgs.append)
    assert got["PJRT_NPROC"] == "1" and "xla_cpu_use_fusion_emitters" not in got["XLA_FLAGS"]
    assert "does not know it" in msgs[0]
    monkeypatch.delenv("XLA_FLAGS")
    monkeypatch.setattr(cpu, "_jaxlib_version", lambda: (0, 10, 2))
    assert configure_mjx_cpu(log=msgs.append)["XLA_FLAGS"] == FUSION_FLAG


def test_keeps_user_settings(monkeypatch, fresh):
    monkeypatch.setenv("PJRT_NPROC", "2")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    msgs = []
    got = configure_mjx_cpu(log=msgs.append)
    assert got == {"PJRT_NPROC": "2", "XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true", "applied": True} and not msgs


def test_after_jax_started_changes_nothing_and_warns(monkeypatch):
    import jax

    jax.devices()                                   # a backend runs from here on
    monkeypatch.delenv("PJRT_NPROC", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "")
    with pytest.warns(RuntimeWarning, match="already started a backend"):
        got = configure_mjx_cpu(log=lambda m: None)
    assert not got["applied"] and got["PJRT_NPROC"] is None
    import os
    assert "PJRT_NPROC" not in os.environ and os.environ["XLA_FLAGS"] == ""


def test_after_jax_started_no_flag_is_needed_from_jaxlib_011(monkeypatch):
    """From jaxlib 0.11 the fusion flag is never added, so PJRT_NPROC set before JAX is all it takes:
    a second call after the backend started reports the settings in effect and does not warn."""
    import warnings

    import jax

    import unisafe_jax.envs.blocks.cpu as cpu

    jax.devices()
    monkeypatch.setattr(cpu, "_jaxlib_version", lambda: (0, 11, 2))
    monkeypatch.setenv("PJRT_NPROC", "1")
    monkeypatch.setenv("XLA_FLAGS", "")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert configure_mjx_cpu(log=lambda m: None)["applied"]
