"""Compiling and loading ``_csrc/activations.c`` (:mod:`torchrl_sc.fast.native`'s library).

The source is compiled with the system C compiler on first use, cached per source, compiler,
flags and CPU, and loaded through :mod:`ctypes`, the way ``torch.compile``'s CPU backend
builds its kernels. No Python or PyTorch headers are needed, only a C compiler.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

__all__ = ["ABI_VERSION", "load"]

_SOURCE = Path(__file__).resolve().parent / "_csrc" / "activations.c"
ABI_VERSION = 6
# -march=native: the library is built on, and cached for, the machine that runs it (the
# CPU's flags are part of the cache key); the second set is for compilers without it.
_FLAG_SETS = (
    ["-O3", "-ffp-contract=fast", "-fno-math-errno", "-march=native"],
    ["-O3", "-ffp-contract=fast", "-fno-math-errno"],
)


def _cache_dir() -> Path:
    root = os.environ.get("TORCHRL_SC_CACHE_DIR")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "torchrl_sc"


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _compile(compiler: str, flags: list[str], cache: Path, path: Path) -> str:
    """Build the library at ``path``; ``""`` or why not. Compiled next to the target and
    renamed, so concurrent processes never load a half-written file; the temporary file
    is removed whatever happens (a compiler that fails, is missing or is not executable
    leaves nothing in the cache)."""
    fd, tmp = tempfile.mkstemp(prefix=".build-", suffix=".so", dir=cache)
    os.close(fd)
    cmd = [compiler, *flags, "-std=c99", "-shared", "-fPIC", str(_SOURCE), "-o", tmp]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            return f"{' '.join(cmd)}: {proc.stderr.strip()[-300:] or f'exit status {proc.returncode}'}"
        if os.path.getsize(tmp) == 0:
            return f"{' '.join(cmd)}: wrote an empty file"
        os.replace(tmp, path)
        return ""
    except OSError as err:  # not found, not executable
        return f"{' '.join(cmd)}: {err}"
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


_P, _I64 = ctypes.c_void_p, ctypes.c_int64
# each exported function's argument types and return type
_SIGNATURES: dict[str, tuple[list, object]] = {
    "torchrl_sc_bias_elu_f32": ([_P, _P] + [_I64] * 4, None),
    "torchrl_sc_bias_elu_bf16": ([_P, _P] + [_I64] * 4, None),
    "torchrl_sc_bias_elu_dot_f32": ([_P, _P] + [_I64] * 3 + [_P, _P, ctypes.c_float, _P, ctypes.c_float, _P], None),
    "torchrl_sc_bias_elu_dot_bf16": ([_P, _P] + [_I64] * 3 + [_P, _P, ctypes.c_float, _P, ctypes.c_float, _P], None),
    "torchrl_sc_layer_norm_tanh_f32": ([_P] * 3 + [_I64] * 3 + [ctypes.c_float, ctypes.c_int], None),
    "torchrl_sc_first_layer_f32": ([_P, _P, _I64, _P, _I64, _P, _I64, _I64, ctypes.c_int], None),
    "torchrl_sc_first_layer_bf16": ([_P, _P, _I64, _P, _I64, _P, _I64, _I64, ctypes.c_int], None),
    "torchrl_sc_elu_backward_f32": ([_P, _P, _I64], None),
    "torchrl_sc_mlp_pack_f32": ([_P, _I64, _I64] + [_P] * 3, None),
    "torchrl_sc_mlp_f32": ([_P, _I64, _I64, _P] + [_I64] * 3 + [_P] * 6, ctypes.c_int),
}


def _library_path(cache: Path, source: bytes, compiler: str, flags: list[str]) -> Path:
    """Where the library built from ``source`` with ``compiler`` and ``flags`` on this CPU is cached."""
    parts = [source, compiler.encode(), " ".join(flags).encode(), _cpu_flags().encode(), platform.machine().encode()]
    key = hashlib.sha256(b"\0".join(parts)).hexdigest()[:16]
    return cache / f"activations-{key}.so"


def load() -> ctypes.CDLL:
    """Compile (or find in the cache) and load the library, its functions typed."""
    source = _SOURCE.read_bytes()
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC)")
    cache = _cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    errors = []
    for flags in _FLAG_SETS:
        path = _library_path(cache, source, compiler, flags)
        if not path.exists():
            error = _compile(compiler, flags, cache, path)
            if error:
                errors.append(error)
                continue
        lib = ctypes.CDLL(str(path))
        if lib.torchrl_sc_abi_version() != ABI_VERSION:
            raise RuntimeError(f"{path} is not this version's library")
        for name, (argtypes, restype) in _SIGNATURES.items():
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = argtypes, restype
        return lib
    raise RuntimeError("compilation failed: " + " | ".join(errors))
