"""The fp32 rollout in C (``rollout_kernels.c``), built for this machine at first use.

A 4096 × 20 plan spends most of its time in the two nets' 200 × 200 GEMMs, which MKL runs
at the machine's GEMM rate. On torch's ops the rest, 6 % of the FLOPs, took 14 % of the time:
the k = 9 first layers (a GEMM too thin for MKL's kernels), four ReLUs, bias copies, the two
heads and the state update, each a pass over a [rows, 200] block plus its dispatch. The C
rollout runs a whole chunk of samples in one call: each first layer with its ReLU in one pass,
the 200² layers on the sgemm torch itself links (MKL's), each head with the last layer's bias
and ReLU (and the state update), so the plan runs close to the GEMM rate.

The library is compiled with the machine's C compiler and its own flags (``-march=native``:
the AVX2/FMA paths where the CPU has them), cached per source, compiler and CPU, and checked
against numpy before use (each kernel on its tail paths, whole rollouts through the sgemm).
Where there is no compiler, no sgemm to call, or the check fails, ``load`` says why and the
rollout keeps torch's ops: the same plans, only slower. The kernels are single-threaded (one
per planner worker): with torch's intra-op threads above one, torch's ops run the rollout.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

SOURCE = Path(__file__).with_name("rollout_kernels.c")
CHECK_TOL = 1e-4  # relative to the outputs' scale: fp32 sums of ≤ 200 terms in another order


@dataclass
class Kernels:
    """The loaded library (ctypes releases the GIL around each call) and the BLAS sgemm it calls."""

    lib: ctypes.CDLL
    isa: str  # "avx2" (hand-blocked AVX2/FMA paths) or "c" (the compiler's vectorised loops)
    path: str
    sgemm: int  # the address of torch's own (MKL) Fortran sgemm_, which the 200² layers run on

    @property
    def name(self) -> str:
        return f"fused-{self.isa}"

    def rollout(self, t: dict[str, torch.Tensor], layers: int, s: torch.Tensor, u: torch.Tensor,
                scratch: tuple[torch.Tensor, torch.Tensor], score: torch.Tensor,
                states: torch.Tensor | None = None, dims: Sequence[int] = ()) -> None:
        """One chunk's rollout (``ss_rollout``): ``t`` a fp32 ``PlanNet``'s tensors, ``s`` [n, 8] the start
        state (padded), ``u`` [H, n, 2] a step-strided view of the actions, ``score`` [n] added to,
        ``states`` [H, n, len(dims)] a step-strided view or None. The value head's bias is the caller's."""
        n = s.shape[0]
        hs = [int(t[f"bd{i}"].shape[0]) for i in range(layers)]
        ptrs = lambda names: (ctypes.c_void_p * layers)(*[t[k].data_ptr() for k in names])  # noqa: E731
        self.lib.ss_rollout(
            self.sgemm, n, u.shape[0], layers, (ctypes.c_long * layers)(*hs), s.data_ptr(), u.data_ptr(), u.stride(0),
            ptrs([f"wv{i}" for i in range(layers)]), ptrs([f"bv{i}" for i in range(layers)]), t["wv_out"].data_ptr(),
            ptrs([f"wd{i}" for i in range(layers)]), ptrs([f"bd{i}" for i in range(layers)]),
            t["wd_out_t"].data_ptr(), t["bd_out_t"].data_ptr(), scratch[0].data_ptr(), scratch[1].data_ptr(),
            score.data_ptr(), None if states is None else states.data_ptr(),
            0 if states is None else states.stride(0), (ctypes.c_long * max(1, len(dims)))(*dims), len(dims))

    # the kernels ss_rollout is made of, one by one (``check`` drives them on their tail paths)
    def layer0(self, s: torch.Tensor, u: torch.Tensor, w: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> None:
        """out = relu([s | u] @ w + b); s [n, ≥ns] and u [n, nu] row-strided, w [ns+nu, h], out [n, h]."""
        n, h = out.shape
        ns = w.shape[0] - u.shape[1]
        self.lib.ss_layer0(n, s.data_ptr(), s.stride(0), ns, u.data_ptr(), u.stride(0), u.shape[1],
                           w.data_ptr(), b.data_ptr(), out.data_ptr(), out.stride(0), h)

    def vhead(self, hidden: torch.Tensor, bh: torch.Tensor | None, w: torch.Tensor, score: torch.Tensor) -> None:
        """score += relu(hidden + bh) @ w."""
        n, h = hidden.shape
        self.lib.ss_vhead(n, hidden.data_ptr(), hidden.stride(0), h, None if bh is None else bh.data_ptr(),
                          w.data_ptr(), score.data_ptr())

    def dhead(self, hidden: torch.Tensor, bh: torch.Tensor | None, w: torch.Tensor, b: torch.Tensor,
              s: torch.Tensor) -> None:
        """s[:, :m] += relu(hidden + bh) @ w.T + b; w [m, h], b [m]."""
        n, h = hidden.shape
        self.lib.ss_dhead(n, hidden.data_ptr(), hidden.stride(0), h, None if bh is None else bh.data_ptr(),
                          w.data_ptr(), b.data_ptr(), w.shape[0], s.data_ptr(), s.stride(0))


def _cpu_key() -> str:
    """What ``-march=native`` depends on: the CPU's model and flags (Linux), else the platform."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    lines = [ln for ln in text.splitlines() if ln.split(":")[0].strip() in ("vendor_id", "cpu family", "model", "flags", "Features")]
    return platform.machine() + "|" + "|".join(dict.fromkeys(lines))


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "softstewart" / "kernels"


def _compile(cc: str, out: Path) -> str | None:
    """Build the library at ``out`` (atomically); None, or why it could not be built."""
    out.parent.mkdir(parents=True, exist_ok=True)
    errors = []
    for arch in (["-march=native"], []):  # a compiler without -march=native still builds the plain loops
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
        os.close(fd)
        cmd = [cc, "-O3", *arch, "-std=c99", "-fPIC", "-shared", "-o", tmp, str(SOURCE)]
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.TimeoutExpired) as e:
            os.unlink(tmp)
            return f"{cc} could not run: {e}"
        if res.returncode == 0:
            os.replace(tmp, out)
            return None
        os.unlink(tmp)
        errors.append(res.stderr.strip().splitlines()[-1] if res.stderr.strip() else f"exit {res.returncode}")
    return f"{cc} failed: {errors[0]}"


def _bind(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    L, P = ctypes.c_long, ctypes.c_void_p
    for name, args in (("ss_layer0", [L, P, L, L, P, L, L, P, P, P, L, L]), ("ss_vhead", [L, P, L, L, P, P, P]),
                       ("ss_dhead", [L, P, L, L, P, P, P, L, P, L]),
                       ("ss_rollout", [P, L, L, L, P, P, P, L, P, P, P, P, P, P, P, P, P, P, P, L, P, L])):
        getattr(lib, name).restype = None
        getattr(lib, name).argtypes = args
    lib.ss_kernel_isa.restype = ctypes.c_int
    lib.ss_kernel_isa.argtypes = []
    return lib


def _torch_symbol(name: str):
    """A function torch's CPU library exports (MKL is linked into it), or None."""
    lib_dir = Path(torch.__file__).parent / "lib"
    for lib in ("libtorch_cpu.so", "libtorch_cpu.dylib"):
        if (lib_dir / lib).exists():
            try:
                return getattr(ctypes.CDLL(str(lib_dir / lib)), name)
            except (OSError, AttributeError):
                return None
    return None


def _torch_sgemm() -> tuple[int | None, str]:
    """The address of the Fortran ``sgemm_`` in torch's CPU library, or why not."""
    fn = _torch_symbol("sgemm_")
    if fn is None:
        return None, "torch's CPU library exports no sgemm_ (a torch built without MKL)"
    return ctypes.cast(fn, ctypes.c_void_p).value, ""


@functools.cache
def _mkl_set_local() -> Callable[[int], int] | None:
    """MKL's ``MKL_Set_Num_Threads_Local`` in torch's CPU library, or None (a torch without MKL)."""
    fn = _torch_symbol("MKL_Set_Num_Threads_Local")
    if fn is not None:
        fn.argtypes, fn.restype = [ctypes.c_int], ctypes.c_int
    return fn


_thread = threading.local()


def match_blas_threads() -> None:
    """Let MKL run as many threads in the calling thread as torch's intra-op setting says.

    torch sets MKL's thread count thread-locally, in the thread that calls ``torch.set_num_threads``;
    in any other thread (a planner worker, the service's control thread) MKL runs one thread per
    core under each GEMM, so two single-threaded workers ran four on two cores (measured: the GEMM on
    two such threads 5-10 % slower than with one MKL thread each). Cheap after its first call per thread.
    """
    n = torch.get_num_threads()
    if getattr(_thread, "blas_threads", None) != n:
        if (fn := _mkl_set_local()) is not None:
            fn(n)
        _thread.blas_threads = n


def _reference_rollout(t, layers, s0, u, dims):
    """``ss_rollout`` in float64 numpy: the check's reference."""
    s = s0.astype(np.float64).copy()
    score = np.zeros(s.shape[0])
    states = []
    relu = lambda x: np.maximum(x, 0.0)  # noqa: E731
    g = {k: v.double().numpy() for k, v in t.items()}
    for step in range(u.shape[0]):
        x = np.concatenate([s[:, :7], u[step]], 1)
        for net in ("v", "d"):
            if net == "d" and step == u.shape[0] - 1 and dims is None:
                break
            h = relu(x @ g[f"w{net}0"] + g[f"b{net}0"])
            for i in range(1, layers):
                h = relu(h @ g[f"w{net}{i}"] + g[f"b{net}{i}"])
            if net == "v":
                score += h @ g["wv_out"]
            else:
                s += h @ g["wd_out_t"].T + g["bd_out_t"][:, 0]
        if dims is not None:
            states.append(s[:, list(dims)].copy())
    return score, (np.stack(states) if dims is not None else None)


def _random_net(rng, hs):
    t = {}
    for net in ("v", "d"):
        width = [9, *hs]
        for i, h in enumerate(hs):
            t[f"w{net}{i}"] = torch.from_numpy((rng.standard_normal((width[i], h)) / width[i] ** 0.5).astype(np.float32))
            t[f"b{net}{i}"] = torch.from_numpy((rng.standard_normal(h) * 0.1).astype(np.float32))
    t["wv_out"] = torch.from_numpy(rng.standard_normal(hs[-1]).astype(np.float32))
    wd = (rng.standard_normal((8, hs[-1])) * 0.01).astype(np.float32)
    wd[7] = 0.0
    t["wd_out_t"] = torch.from_numpy(wd)
    bd = (rng.standard_normal((8, 1)) * 0.01).astype(np.float32)
    bd[7] = 0.0
    t["bd_out_t"] = torch.from_numpy(bd)
    return t


def _rel(got, want) -> float:
    return float(np.abs(np.asarray(got, np.float64) - want).max() / (np.abs(want).max() + 1e-6))


def check(k: Kernels, seed: int = 0) -> str | None:
    """None when the kernels match numpy, else why: each kernel on odd rows and widths (every tail path),
    and whole rollouts through torch's sgemm (nets of one to three layers, with and without states)."""
    rng = np.random.default_rng(seed)
    worst = 0.0
    for n, h in ((13, 200), (8, 24), (5, 12), (1, 8), (6, 7)):
        x = rng.standard_normal((n, 9)).astype(np.float32)
        s = torch.from_numpy(np.concatenate([x[:, :7], np.zeros((n, 1), np.float32)], 1))
        u = torch.from_numpy(x[:, 7:].copy())
        w0 = torch.from_numpy(rng.standard_normal((9, h)).astype(np.float32))
        b0 = torch.from_numpy(rng.standard_normal(h).astype(np.float32))
        out = torch.empty(n, h)
        k.layer0(s, u, w0, b0, out)
        worst = max(worst, _rel(out, np.maximum(x.astype(np.float64) @ w0.double().numpy() + b0.double().numpy(), 0)))
        hid = torch.from_numpy(rng.standard_normal((n, h)).astype(np.float32))
        bh = torch.from_numpy(rng.standard_normal(h).astype(np.float32))
        relu = np.maximum(hid.double().numpy() + bh.double().numpy(), 0.0)
        wv = torch.from_numpy(rng.standard_normal(h).astype(np.float32))
        score = torch.from_numpy(rng.standard_normal(n).astype(np.float32))
        want = score.double().numpy() + relu @ wv.double().numpy()
        k.vhead(hid, bh, wv, score)
        worst = max(worst, _rel(score, want))
        wd = torch.from_numpy(rng.standard_normal((8, h)).astype(np.float32))
        bd = torch.from_numpy(rng.standard_normal(8).astype(np.float32))
        st = torch.from_numpy(rng.standard_normal((n, 8)).astype(np.float32))
        want = st.double().numpy() + relu @ wd.double().numpy().T + bd.double().numpy()
        k.dhead(hid, bh, wd, bd, st)
        worst = max(worst, _rel(st, want))
    for hs, n, dims in (((16, 16), 11, (0, 1, 2, 3)), ((24, 12, 8), 6, None), ((8,), 5, (2,))):
        t = _random_net(rng, hs)
        s0 = np.concatenate([rng.standard_normal((n, 7)) * 0.1, np.zeros((n, 1))], 1).astype(np.float32)
        u = rng.uniform(-1, 1, (4, n, 2)).astype(np.float32)
        want_score, want_states = _reference_rollout(t, len(hs), s0, u, dims)
        score = torch.zeros(n)
        states = torch.empty(4, n, len(dims)) if dims is not None else None
        scratch = (torch.empty(n * max(hs)), torch.empty(n * max(hs)))
        k.rollout(t, len(hs), torch.from_numpy(s0.copy()), torch.from_numpy(u), scratch, score, states, dims or ())
        worst = max(worst, _rel(score, want_score))
        if dims is not None:
            worst = max(worst, _rel(states, want_states))
    if not worst <= CHECK_TOL:  # also catches NaN
        return f"the fused kernels disagree with numpy (relative error {worst:.2g} > {CHECK_TOL:g})"
    return None


@functools.cache
def load() -> tuple[Kernels | None, str]:
    """(the kernels, "") or (None, why not): built once per machine, then loaded from the cache."""
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if not cc:
        return None, "no C compiler (cc, gcc or clang) on PATH"
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired) as e:
        return None, f"{cc} could not run: {e}"
    key = hashlib.sha256("\n".join([SOURCE.read_text(), cc, version, _cpu_key()]).encode()).hexdigest()[:16]
    path = _cache_dir() / f"rollout-{key}.so"
    try:
        if not path.exists() and (why := _compile(cc, path)):
            return None, why
        lib = _bind(path)
    except OSError as e:
        return None, f"the fused kernels could not be built or loaded: {e}"
    sgemm, why = _torch_sgemm()
    if sgemm is None:
        return None, why
    k = Kernels(lib, "avx2" if lib.ss_kernel_isa() else "c", str(path), sgemm)
    if why := check(k):
        return None, why
    return k, ""
