"""Speed settings: the hardware probe and the auto selection, with the probe replaced."""

from __future__ import annotations

import os

import pytest
import torch

from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import ConfigError, CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.speed import choice as S
from plcql_ray.core.update import PLCQLUpdater

NATIVE = S.Hardware("cpu", "test CPU", "AVX512", True, "CPU has amx_bf16")
AVX2 = S.Hardware("cpu", "test CPU", "AVX2", False, "CPU has no avx512_bf16 or amx_bf16")
H100 = S.Hardware("cuda", "H100", "sm_90", True, "compute capability 9.0 >= 8.0")
T4 = S.Hardware("cuda", "T4", "sm_75", False, "compute capability 7.5 < 8.0")


class Timer:
    """A measurement stub: microseconds per transition per (precision, compiled)."""

    def __init__(self, times, fail_compile=False):
        self.times, self.fail_compile, self.calls = times, fail_compile, []

    def __call__(self, precision, compiled):
        self.calls.append((precision, compiled))
        if compiled and self.fail_compile:
            raise RuntimeError("no C++ compiler")
        return self.times[(precision, compiled)]


FAST_BF16 = {
    ("float32", False): 100.0,
    ("bfloat16", False): 50.0,
    ("float32", True): 70.0,
    ("bfloat16", True): 30.0,
}
EMULATED_BF16 = {
    ("float32", False): 100.0,
    ("bfloat16", False): 800.0,
    ("float32", True): 70.0,
    ("bfloat16", True): 700.0,
}


def test_auto_uses_bf16_only_with_native_support_and_a_faster_measurement():
    t = Timer(FAST_BF16)
    c = S.choose("auto", "auto", NATIVE, t)
    assert (c.penalty_precision, c.compile) == ("bfloat16", True)
    assert "2.00x faster" in c.reason and c.measured["bf16_eager"] == 50.0
    # no native bf16: fp32 without even measuring bf16
    t = Timer(EMULATED_BF16)
    c = S.choose("auto", "auto", AVX2, t)
    assert c.penalty_precision == "float32" and c.compile is True
    assert all(p == "float32" for p, _ in t.calls)
    assert "no avx512_bf16" in c.reason
    # native, but the measurement says bf16 is slower: fp32
    c = S.choose("auto", False, NATIVE, Timer(EMULATED_BF16))
    assert c.penalty_precision == "float32" and c.compile is False
    assert "measured only 0.12x" in c.reason


def test_auto_on_cuda_follows_compute_capability():
    assert S.choose("auto", False, H100, Timer(FAST_BF16)).penalty_precision == "bfloat16"
    t = Timer(FAST_BF16)
    assert S.choose("auto", False, T4, t).penalty_precision == "float32"
    assert t.calls == []  # nothing to measure: explicit compile, no bf16 candidate


def test_near_tie_keeps_float32_and_eager():
    tie = {
        ("float32", False): 100.0,
        ("bfloat16", False): 95.0,
        ("float32", True): 96.0,
        ("bfloat16", True): 90.0,
    }
    c = S.choose("auto", "auto", NATIVE, Timer(tie))
    assert (c.penalty_precision, c.compile) == ("float32", False)


def test_compile_auto_falls_back_to_eager_when_compiling_fails():
    c = S.choose("float32", "auto", AVX2, Timer(FAST_BF16, fail_compile=True))
    assert c.compile is False and "compiling failed (RuntimeError: no C++ compiler)" in c.reason


def test_explicit_settings_are_obeyed_and_bf16_without_hardware_warns():
    t = Timer(FAST_BF16)
    c = S.choose("float32", True, NATIVE, t)
    assert (c.penalty_precision, c.compile) == ("float32", True) and t.calls == []
    with pytest.warns(UserWarning, match="without native bf16"):
        c = S.choose("bfloat16", False, AVX2, Timer(EMULATED_BF16))
    assert c.penalty_precision == "bfloat16" and c.warnings
    assert not S.choose("bfloat16", False, NATIVE, None).warnings


@pytest.mark.parametrize(
    "flags,cap,isa,native",
    [
        ({"avx2", "fma"}, "AVX2", "", False),
        ({"avx2", "avx512f", "avx512_bf16"}, "AVX512", "", True),
        ({"avx2", "avx512f", "amx_bf16", "amx_tile"}, "AVX512", "", True),
        ({"avx2", "avx512f", "amx_bf16"}, "AVX2", "", False),  # ATEN_CPU_CAPABILITY=avx2
        ({"avx2", "avx512f", "amx_bf16"}, "AVX512", "AVX2", False),  # ONEDNN_MAX_CPU_ISA=AVX2
        ({"avx2", "avx512f"}, "AVX512", "", False),  # AVX-512 without bf16
    ],
)
def test_cpu_probe(monkeypatch, flags, cap, isa, native):
    monkeypatch.setattr(S, "_cpu_flags", lambda: set(flags))
    monkeypatch.setattr(S.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: cap)
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", isa)
    hw = S.probe_hardware("cpu")
    assert hw.native_bf16 is native and hw.capability == cap and hw.reason


def test_config_accepts_auto_and_rejects_others():
    CoreConfig(penalty_precision="auto", compile="auto").validate(3)
    with pytest.raises(ConfigError, match="penalty_precision"):
        CoreConfig(penalty_precision="fp16").validate(3)
    with pytest.raises(ConfigError, match="compile"):
        CoreConfig(compile="sometimes").validate(3)


SPEC = AgentSpec.continuous(3, 12, 4, 2)


def _small(**kw):
    return CoreConfig(
        critic_hidden=(16, 16),
        actor_hidden=(16,),
        par_hidden=(16,),
        ensemble_size=3,
        cql_samples=4,
        **kw,
    )


def test_prepare_measures_without_touching_training_state():
    up = PLCQLUpdater(_small(penalty_precision="auto", compile=False), SPEC, seed=3)
    ref = PLCQLUpdater(_small(), SPEC, seed=3)
    rng = up.gen.get_state().clone()
    params = [p.detach().clone() for p in up.nets.parameters()]
    c = up.prepare(64, hardware=NATIVE)  # real measurement on this CPU
    assert c.penalty_precision in ("float32", "bfloat16")
    assert set(c.measured) == {"fp32_eager", "bf16_eager"}
    assert all(v > 0 for v in c.measured.values())
    assert torch.equal(up.gen.get_state(), rng)
    assert all(torch.equal(a, b) for a, b in zip(params, up.nets.parameters()))
    assert all(p.grad is None for p in up.nets.critic.parameters())
    # and without native bf16 it is float32, so the update equals an explicit float32 run
    up2 = PLCQLUpdater(_small(penalty_precision="auto", compile=False), SPEC, seed=3)
    assert up2.prepare(64, hardware=AVX2).penalty_precision == "float32"
    b = random_batch(SPEC, 64)
    r1, r2 = up2.update(b), ref.update(b)
    assert r1.critic_td == r2.critic_td and r1.penalty == r2.penalty


def test_resume_keeps_the_stored_choice():
    up = PLCQLUpdater(_small(penalty_precision="auto", compile=False), SPEC, seed=0)
    up.set_speed(S.SpeedChoice("bfloat16", False, "test", NATIVE.to_dict()))
    state = up.state_dict()
    again = PLCQLUpdater(_small(penalty_precision="auto", compile=False), SPEC, seed=0)
    again.load_state_dict(state)
    assert again.path.precision == "bfloat16"
    # an explicit setting in the resumed run's config wins over the stored one
    explicit = PLCQLUpdater(_small(penalty_precision="float32", compile=False), SPEC, seed=0)
    explicit.load_state_dict(state)
    assert explicit.prepare(64).penalty_precision == "float32"


GLIBC = __import__("platform").libc_ver()[0] == "glibc"
_FAULTS = """
import resource, torch
from plcql_ray.core.batch import random_batch
from plcql_ray.core.config import CoreConfig
from plcql_ray.core.spec import AgentSpec
from plcql_ray.core.update import PLCQLUpdater
torch.set_num_threads(1)
spec = AgentSpec.continuous(3, 54, 18, 5, low=0.0, high=1.0)
up = PLCQLUpdater(CoreConfig(ensemble_size=10, penalty_precision="float32",
                             compile=False).validate(3), spec, seed=0)
b = random_batch(spec, 64)
for _ in range(3):
    up.update(b)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    up.update(b)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 5)
"""


@pytest.mark.skipif(not GLIBC, reason="the malloc settings are glibc's")
def test_updates_reuse_freed_memory_without_page_faults():
    """A CPU updater keeps freed tensor memory in the process (``retain_freed_memory``):
    after warm-up an update touches almost no new pages, where glibc's defaults return
    the freed activations to the system and fault them in again at every update
    (about 6,000 page faults per update at these shapes)."""
    import os
    import subprocess
    import sys

    faults = {}
    for flag in ("1", "0"):
        env = {**os.environ, "PLCQL_RETAIN_FREED_MEMORY": flag}
        out = subprocess.run(
            [sys.executable, "-c", _FAULTS], env=env, check=True, capture_output=True, text=True
        ).stdout
        faults[flag] = float(out.split()[-1])
    assert faults["0"] > 1_000, faults  # the defaults' behaviour the setting removes
    assert faults["1"] < faults["0"] / 4, faults


def test_retain_freed_memory_is_once_per_process_and_can_be_switched_off(monkeypatch):
    monkeypatch.setattr(S, "_ALLOCATOR", None)
    monkeypatch.setenv("PLCQL_RETAIN_FREED_MEMORY", "0")
    assert S.retain_freed_memory() is False
    monkeypatch.setenv("PLCQL_RETAIN_FREED_MEMORY", "1")
    assert S.retain_freed_memory() is False  # decided once per process
    monkeypatch.setattr(S, "_ALLOCATOR", None)
    assert S.retain_freed_memory() is GLIBC


def test_compile_cache_is_separate_per_imitated_cpu_level(monkeypatch, tmp_path):
    """torch.compile's caches are not keyed by ATEN_CPU_CAPABILITY: a graph cached at the
    machine's own kernel level and reused under an imitated AVX2 level gave NaNs, so the
    imitated level gets a directory of its own; without the variable nothing changes."""
    from plcql_ray.core.speed.choice import separate_compile_cache

    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    assert separate_compile_cache() is None
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "inductor")
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "AVX2")
    assert separate_compile_cache() == str(tmp_path / "inductor_avx2")
    assert separate_compile_cache() == str(tmp_path / "inductor_avx2")  # idempotent
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "inductor_avx2")
