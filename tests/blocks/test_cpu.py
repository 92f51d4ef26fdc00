"""configure_mjx_cpu sets the two CPU settings MJX needs and keeps what the user set."""

from unisafe_jax.envs.blocks.cpu import FUSION_FLAG, configure_mjx_cpu


def test_sets_missing_settings(monkeypatch):
    monkeypatch.delenv("PJRT_NPROC", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    msgs = []
    got = configure_mjx_cpu(log=msgs.append)
    assert got["PJRT_NPROC"] == "1"
    assert got["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {FUSION_FLAG}"
    assert msgs and "PJRT_NPROC=1" in msgs[0]


def test_keeps_user_settings(monkeypatch):
    monkeypatch.setenv("PJRT_NPROC", "2")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    msgs = []
    got = configure_mjx_cpu(log=msgs.append)
    assert got == {"PJRT_NPROC": "2", "XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"} and not msgs
