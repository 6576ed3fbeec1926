"""The CPU this process runs on: its model and the instruction-set extensions that decide which
numerical kernels torch, MuJoCo and numpy pick.

Two machines of the same kind can differ here (an AMD EPYC with AVX2 only, an Intel Xeon with
AVX-512): their float results differ in the last bits, and a chaotic rollout amplifies those bits
into different numbers. Anything that compares with numbers recorded elsewhere (the golden
fingerprint, benchmarks/fingerprint.py) records and checks this signature.
"""

from __future__ import annotations

import platform

#: the ISA extensions that select different float kernels (oneDNN/MKL/OpenBLAS/MuJoCo); a CPU's
#: signature lists those it has, in this order
ISA_FLAGS = ("sse4_2", "avx", "fma", "avx2", "avx512f", "avx512dq", "avx512bw", "avx512vl",
             "avx512_vnni", "avx512_bf16", "avx512_fp16", "avx_vnni", "amx_tile", "amx_bf16",
             "amx_int8")


def _cpuinfo(path: str = "/proc/cpuinfo") -> tuple[str, set[str]]:
    """(model name, flags) of the first processor in ``path`` (Linux); ("", set()) elsewhere."""
    model, flags = "", set()
    try:
        with open(path) as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not model:
                    model = value.strip()
                elif key == "flags" and not flags:
                    flags = set(value.split())
                if model and flags:
                    break
    except OSError:
        pass
    return model, flags


def signature(cpuinfo: str = "/proc/cpuinfo") -> dict:
    """``{"model": ..., "isa": [...], "machine": ...}``: the CPU model name, the ISA extensions of
    ``ISA_FLAGS`` it has, and the machine architecture. Two processes whose signatures are equal
    run the same kernels."""
    model, flags = _cpuinfo(cpuinfo)
    return {"model": model or platform.processor() or "unknown",
            "isa": [f for f in ISA_FLAGS if f in flags],
            "machine": platform.machine()}


def describe(sig: dict | None = None) -> str:
    """One line: ``AMD EPYC (x86_64; avx2 fma ...)``."""
    sig = signature() if sig is None else sig
    isa = " ".join(sig.get("isa", ())) or "no listed ISA extensions"
    return f"{sig.get('model', 'unknown')} ({sig.get('machine', '?')}; {isa})"


def has_native_bf16(sig: dict | None = None) -> bool:
    """Whether the CPU computes bf16 matrix products in hardware (AVX-512 BF16 or AMX); without
    them torch emulates bf16 in fp32 and autocast is much slower than fp32."""
    isa = set((signature() if sig is None else sig).get("isa", ()))
    return bool(isa & {"avx512_bf16", "amx_bf16"})
