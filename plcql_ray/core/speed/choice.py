"""Speed settings that fit the machine: bf16 penalty matmuls and ``torch.compile``.

Neither changes the math (bf16 changes rounding: 0.2-0.6% relative gradient error
measured), but both can make an update several times slower on the wrong hardware: a
CPU without native bf16 (AVX2 only, or AVX-512 without ``avx512_bf16``/AMX) emulates
bf16 matmuls several times slower than fp32. ``"auto"`` therefore uses bf16 only where the
device has native bf16 matmuls *and* a short measurement on the run's own shapes
confirms it is faster; ``compile="auto"`` compiles and keeps the compiled penalty only
where it measured faster (and falls back to eager where compiling fails, e.g. no C++
compiler).

The decision is a pure function of a hardware probe and a measurement callable, so
tests replace both (``choose``). ``PLCQLUpdater.prepare`` supplies the real ones.
"""

from __future__ import annotations

import os
import platform
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import torch

from plcql_ray.core.results import SpeedChoice

# bf16 must beat fp32 (and compiled must beat eager) by this factor to be chosen: a
# near-tie stays on the simpler, deterministic-across-machines setting.
MARGIN = 1.10
# oneDNN ISA limits (ONEDNN_MAX_CPU_ISA) below which its bf16 matmuls are emulated
_ONEDNN_NO_BF16 = (
    "SSE41",
    "AVX",
    "AVX2",
    "AVX2_VNNI",
    "AVX2_VNNI_2",
    "AVX512_CORE",
    "AVX512_CORE_VNNI",
)


@dataclass(frozen=True)
class Hardware:
    """What the device offers for bf16 matmuls."""

    device: str  # "cpu" or "cuda"
    name: str  # CPU model or GPU name
    capability: str  # torch's CPU kernel level ("AVX2", "AVX512", ...) or "sm_90"
    native_bf16: bool
    reason: str  # why native_bf16 is what it is, in words

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def probe_hardware(device: torch.device | str = "cpu") -> Hardware:
    """Native bf16 matmuls: CPU with AVX512_BF16 or AMX (and torch/oneDNN allowed to use
    them), Arm with the bf16 extension; CUDA with compute capability 8.0 or newer."""
    device = torch.device(device)
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        name = torch.cuda.get_device_name(device)
        ok = major >= 8
        return Hardware(
            "cuda",
            name,
            f"sm_{major}{minor}",
            ok,
            f"compute capability {major}.{minor} {'>=' if ok else '<'} 8.0 (bf16 tensor cores)",
        )
    if device.type != "cpu":
        return Hardware(
            device.type,
            device.type,
            "unknown",
            False,
            f"no bf16 probe for device type {device.type!r}",
        )
    cap = torch.backends.cpu.get_cpu_capability()  # honours ATEN_CPU_CAPABILITY
    flags = _cpu_flags()
    model = _cpu_model()
    isa_limit = os.environ.get("ONEDNN_MAX_CPU_ISA", "").upper()
    if platform.machine() in ("aarch64", "arm64"):
        ok = "bf16" in flags
        return Hardware(
            "cpu",
            model,
            cap,
            ok,
            "Arm bf16 extension" if ok else "Arm CPU without the bf16 extension",
        )
    hw = [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
    if not hw:
        return Hardware(
            "cpu",
            model,
            cap,
            False,
            f"CPU has no avx512_bf16 or amx_bf16 (torch kernels: {cap}); "
            "bf16 matmuls would be emulated",
        )
    if not cap.startswith("AVX512"):
        return Hardware(
            "cpu",
            model,
            cap,
            False,
            f"CPU has {'/'.join(hw)} but torch runs {cap} kernels "
            "(ATEN_CPU_CAPABILITY); bf16 would be emulated",
        )
    if isa_limit in _ONEDNN_NO_BF16:
        return Hardware(
            "cpu",
            model,
            cap,
            False,
            f"CPU has {'/'.join(hw)} but ONEDNN_MAX_CPU_ISA={isa_limit} "
            "keeps oneDNN from its bf16 kernels",
        )
    return Hardware("cpu", model, cap, True, f"CPU has {'/'.join(hw)} ({cap} kernels)")


# glibc's malloc (``mallopt`` parameters): the largest mmap threshold it accepts on 64-bit,
# and a trim threshold no update's freed activations reach
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD = 32 << 20
_TRIM_THRESHOLD = 1 << 30
_ALLOCATOR: bool | None = None  # this process's result of ``retain_freed_memory``


def separate_compile_cache() -> str | None:
    """Give ``torch.compile``'s on-disk caches a directory of their own per CPU kernel
    level where ``ATEN_CPU_CAPABILITY`` overrides the machine's (imitating an AVX2 CPU on
    an AVX-512 one): the caches are not keyed by it, and a graph compiled and cached at
    one level, reused at the other, computed NaNs from the second update on. The level is
    appended to the directory in use (``TORCHINDUCTOR_CACHE_DIR``, which Ray's workers
    get set, or torch's default). Nothing changes where the variable is unset. Returns
    the directory set, or None."""
    level = os.environ.get("ATEN_CPU_CAPABILITY")
    if not level:
        return None
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    base = os.environ.get("TORCHINDUCTOR_CACHE_DIR") or cache_dir()
    suffix = f"_{level.lower()}"
    path = base if base.endswith(suffix) else base.rstrip("/\\") + suffix
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = path
    return path


def retain_freed_memory() -> bool:
    """Keeps the CPU's freed tensor memory in the process for the next update (glibc).

    Torch frees an update's activations to malloc, and glibc by default returns memory
    at the top of its heap to the system once more than a few MB are free there, and
    serves large allocations with fresh mmaps: the next update then page-faults the same
    few MB in again (thousands of page faults per update at paper shapes;
    docs/performance.md). Here malloc keeps freed memory up to 1 GiB and serves
    allocations up to 32 MiB from its heap, so the process's resident memory stays near
    its peak.

    Once per process; not on other C libraries (musl, macOS) or where
    ``PLCQL_RETAIN_FREED_MEMORY=0``. Returns whether the settings are in effect."""
    global _ALLOCATOR
    if _ALLOCATOR is None:
        _ALLOCATOR = False
        if (
            os.environ.get("PLCQL_RETAIN_FREED_MEMORY", "1") != "0"
            and platform.system() == "Linux"
            and platform.libc_ver()[0] == "glibc"
        ):
            try:
                import ctypes

                libc = ctypes.CDLL("libc.so.6")
                _ALLOCATOR = bool(libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(
                    libc.mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
                )
            except (OSError, AttributeError):
                _ALLOCATOR = False
    return _ALLOCATOR


# measure(precision, compiled) -> microseconds per transition; raises if compiling fails
Measure = Callable[[str, bool], float]


def choose(
    precision: str,
    compile: bool | str,
    hardware: Hardware,
    measure: Measure | None,
    compile_seconds: Callable[[], float] | None = None,
) -> SpeedChoice:
    """Resolve ``penalty_precision`` ("auto" | "float32" | "bfloat16") and ``compile``
    ("auto" | True | False) for ``hardware``; ``measure`` is called only where "auto"
    needs a measurement (precision first, eager; then compiled vs eager)."""
    measured: dict[str, float] = {}
    warns: list[str] = []
    requested = {"penalty_precision": precision, "compile": compile}

    def m(p: str, c: bool) -> float:
        key = f"{'bf16' if p == 'bfloat16' else 'fp32'}_{'compiled' if c else 'eager'}"
        if key not in measured:
            if measure is None:
                raise ValueError("speed 'auto' needs a measurement function")
            measured[key] = float(measure(p, c))
        return measured[key]

    # --- precision ---
    if precision == "float32":
        prec, why_p = "float32", "float32 as configured"
    elif precision == "bfloat16":
        prec, why_p = "bfloat16", "bfloat16 as configured"
        if not hardware.native_bf16:
            w = (
                f"penalty_precision=bfloat16 without native bf16 ({hardware.reason}): "
                "expect it to be several times slower than float32"
            )
            warns.append(w)
            warnings.warn(w, stacklevel=2)
    elif precision == "auto":
        if not hardware.native_bf16:
            prec, why_p = "float32", f"float32: {hardware.reason}"
        else:
            t32, t16 = m("float32", False), m("bfloat16", False)
            if t16 * MARGIN < t32:
                prec, why_p = (
                    "bfloat16",
                    (f"bfloat16: {hardware.reason}, measured {t32 / t16:.2f}x faster than float32"),
                )
            else:
                prec, why_p = (
                    "float32",
                    (
                        f"float32: native bf16 ({hardware.reason}) but "
                        f"measured only {t32 / t16:.2f}x float32's speed"
                    ),
                )
    else:
        raise ValueError(
            f"penalty_precision: expected 'auto', 'float32' or 'bfloat16', got {precision!r}"
        )

    # --- compile ---
    if compile is True or compile is False:
        comp, why_c = bool(compile), f"{'compiled' if compile else 'eager'} as configured"
    elif compile == "auto":
        try:
            tc = m(prec, True)
        except Exception as e:  # no C++ compiler, unsupported backend, ...
            comp, why_c = False, f"eager: compiling failed ({type(e).__name__}: {e})"[:300]
        else:
            te = m(prec, False)
            comp = tc * MARGIN < te
            why_c = (
                f"{'compiled' if comp else 'eager'}: compiled measured {te / tc:.2f}x eager's speed"
            )
    else:
        raise ValueError(f"compile: expected 'auto', true or false, got {compile!r}")
    if compile_seconds is not None:
        cs = compile_seconds()
        if cs:
            measured["compile_s"] = cs
    return SpeedChoice(
        prec, comp, f"{why_p}; {why_c}", hardware.to_dict(), measured, requested, tuple(warns)
    )
