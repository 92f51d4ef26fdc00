"""``unisafe_jax.io.device_info``: every results.json says which machine made it, down to the CPU model
and the XLA flags (the keys that decide whether two runs' figures can agree bit for bit)."""

import os
import platform

import jax

from unisafe_jax import io


def _first_model_name() -> str | None:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.partition(":")[2].strip()
    except OSError:
        return None
    return None


def test_device_info_names_the_cpu_model_versions_and_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
    info = io.device_info()
    expected = _first_model_name() or platform.processor() or "unknown"
    assert info["cpu_model"] == expected
    assert info["xla_flags"] == "--xla_cpu_use_fusion_emitters=false"
    assert info["jax_version"] == jax.__version__
    assert info["jaxlib_version"] and info["jaxlib_version"] != "unknown"
    assert info["cpu_count"] == os.cpu_count()
    assert info["backend"] == jax.default_backend()


def test_cpu_model_without_proc_cpuinfo_falls_back(monkeypatch):
    real_open = open

    def no_cpuinfo(path, *a, **k):
        if str(path) == "/proc/cpuinfo":
            raise FileNotFoundError(path)
        return real_open(path, *a, **k)

    monkeypatch.setattr("builtins.open", no_cpuinfo)
    monkeypatch.setattr(platform, "processor", lambda: "")
    assert io.cpu_model() == "unknown"
    monkeypatch.setattr(platform, "processor", lambda: "x86_64")
    assert io.cpu_model() == "x86_64"


def test_device_line_names_the_machine_and_tolerates_old_records():
    line = io.device_line({"backend": "cpu", "device_kind": "cpu", "device_count": 1, "cpu_model": "AMD EPYC",
                           "jax_version": "0.10.2"})
    assert line == "cpu (cpu x 1; AMD EPYC; jax 0.10.2)"
    # a results.json written before cpu_model was recorded
    assert io.device_line({"backend": "gpu", "device_kind": "NVIDIA H100", "device_count": 1}) == "gpu (NVIDIA H100 x 1)"
