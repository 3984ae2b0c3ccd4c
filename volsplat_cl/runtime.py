"""OpenCL runtime: device choice, context and queue, program build + cache, the launch layer
(kernel arguments typed from each kernel's signature; defines, vector width and local size from
the device limits), torch <-> buffer exchange, and the backend switch ("auto" | "opencl" |
"torch"). The contract is docs/design.md, "The launch layer".

Every op calls :func:`resolve_backend` first. "auto" uses OpenCL when a device is found and
falls back to the torch reference with one warning when none is; "opencl" raises
:class:`OpenCLUnavailable` instead. Environment:

* ``VOLSPLAT_BACKEND``   default backend for ops called with ``backend=None``.
* ``VOLSPLAT_CL_DEVICE`` device index (as ``volsplat-cl devices`` numbers them) or a name substring.
  Without it the default is the fastest device that passes the self-test (see
  :mod:`volsplat_cl.device_choice`); a named device that fails it is refused, with the reason.
* ``VOLSPLAT_CL_SKIP_SELFTEST=1`` trusts devices without their self-test verdict (a device
  known to give wrong values can then be used, to study it); the default is then the first GPU,
  else the first CPU driver.
* ``VOLSPLAT_CL_LIMITS`` pretend the device is smaller than it is, e.g.
  ``max_work_group_size=64,local_mem_size=16384,fp64=0,int64_atomics=0``; kernels choose launch
  shapes from :attr:`Runtime.limits`, so this exercises the paths of small mobile GPUs
  (``is_cpu=0`` selects the launch shapes meant for GPUs).
* ``VOLSPLAT_CL_HOST_POOL_MB`` (default 1024): how many MiB of free host blocks the pool of
  kernel outputs keeps for reuse on host-unified devices (see :class:`HostOutputPool`); 0 keeps
  none.
* ``VOLSPLAT_CL_SYNC=1`` waits for every kernel launch to finish (like CUDA_LAUNCH_BLOCKING):
  an error or an Oclgrind report then belongs to the launch that caused it. The Oclgrind target
  sets it.

On the Oclgrind simulator the runtime allocates every device buffer on its own and never reuses
or releases it, and zero-fills by a host write: see :meth:`Runtime._allocate` for why.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import numbers
import os
import pathlib
import re
import sys
import threading
import warnings
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np
import torch

from . import device_choice

BACKENDS = ("auto", "opencl", "torch")
# Where Debian's oclgrind package puts its ICD library (the simulator the Oclgrind tests use).
OCLGRIND_ICD = os.environ.get("VOLSPLAT_OCLGRIND_ICD", "/usr/lib/oclgrind/liboclgrind-rt-icd.so")

_TORCH_TO_NUMPY = {
    torch.float32: np.float32,
    torch.float64: np.float64,
    torch.int32: np.int32,
    torch.int64: np.int64,
    torch.uint8: np.uint8,
    torch.int8: np.int8,
    torch.int16: np.int16,
}


class OpenCLUnavailable(RuntimeError):
    """No usable OpenCL platform/device (or pyopencl is not installed)."""


class DeviceFeatureError(RuntimeError):
    """The chosen OpenCL device lacks a feature the call needs (for example fp64)."""


class KernelBuildError(RuntimeError):
    """An OpenCL program failed to build; the message carries the build log."""


class KernelArgumentError(TypeError):
    """A launch passed an argument that does not fit the kernel's declared parameter."""


# --------------------------------------------------------------------------------------------
# Backend switch


_backend_override = threading.local()
_warned: set = set()


def _warn_once(key: str, message: str) -> None:
    if key not in _warned:
        _warned.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def default_backend() -> str:
    override = getattr(_backend_override, "value", None)
    if override is not None:
        return override
    value = os.environ.get("VOLSPLAT_BACKEND", "auto").strip().lower() or "auto"
    if value not in BACKENDS:
        raise ValueError(f"VOLSPLAT_BACKEND must be one of {BACKENDS}, got {value!r}")
    return value


@contextlib.contextmanager
def use_backend(backend: str) -> Iterator[None]:
    """Make ``backend`` the default of every op called with ``backend=None`` in this thread."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    previous = getattr(_backend_override, "value", None)
    _backend_override.value = backend
    try:
        yield
    finally:
        _backend_override.value = previous


def backend_scope(backend: Optional[str]):
    """The scope a process that starts work runs in: ``use_backend(backend)`` for a backend
    chosen there (the CLI's ``--backend``, ``train(backend=)``), else the process default
    (``VOLSPLAT_BACKEND`` or ``auto``)."""
    return use_backend(backend) if backend else contextlib.nullcontext()


def resolve_backend(backend: Optional[str] = None, dtype: Optional[torch.dtype] = None,
                    tensors: Sequence[torch.Tensor] = ()) -> str:
    """Return "opencl" or "torch" for an op call.

    ``dtype`` is the floating type the kernels would run in; ``tensors`` are the op's inputs
    (OpenCL kernels read host tensors, so tensors on an accelerator go to the torch path).
    """
    requested = default_backend() if backend is None else backend
    if requested not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {requested!r}")
    if requested == "torch":
        return "torch"
    on_host = all(t.device.type == "cpu" for t in tensors)
    if requested == "opencl":
        if not on_host:
            raise ValueError("backend='opencl' takes CPU tensors; got tensors on "
                             f"{sorted({str(t.device) for t in tensors})}")
        rt = get_runtime()  # raises OpenCLUnavailable with the reason
        if dtype is not None:
            rt.check_dtype(dtype)
        return "opencl"
    # auto
    if not on_host:
        return "torch"
    try:
        rt = get_runtime()
    except OpenCLUnavailable as exc:
        _warn_once("no-opencl", f"volsplat-cl: no OpenCL device ({exc}); using the torch backend")
        return "torch"
    if dtype is not None and not rt.supports_dtype(dtype):
        _warn_once(f"dtype-{dtype}", f"volsplat-cl: OpenCL device {rt.device_name!r} has no "
                                     f"{dtype} support; using the torch backend for it")
        return "torch"
    return "opencl"


# --------------------------------------------------------------------------------------------
# Devices


@dataclasses.dataclass(frozen=True)
class DeviceLimits:
    """What kernels may rely on; possibly narrowed by VOLSPLAT_CL_LIMITS."""

    max_work_group_size: int
    local_mem_size: int
    compute_units: int
    fp64: bool
    fp16: bool
    int64_atomics: bool
    host_unified_memory: bool
    is_cpu: bool
    vector_width_float: int = 1   # widest float vector kernels should use (native width)
    vector_width_double: int = 1


@dataclasses.dataclass(frozen=True)
class DeviceInfo:
    index: int
    platform: str
    name: str
    version: str
    type: str
    limits: DeviceLimits
    driver: str = ""

    @property
    def label(self) -> str:
        return f"{self.platform}: {self.name}"


def venv_icd_libraries(prefix: Optional[str] = None) -> List[str]:
    """OpenCL drivers pip installed into this environment that the ICD loader would not find.

    The loader reads /etc/OpenCL/vendors only, and Intel's CPU runtime (``intel-opencl-rt``)
    ships ``<prefix>/etc/OpenCL/vendors/intel-cpu.icd`` naming a placeholder path
    (/opt/anaconda1anaconda2anaconda3/lib/libintelocl.so) that a conda post-link script would
    have fixed. Each .icd there whose library is in ``<prefix>/lib`` (or exists as named) gives
    that library's path; .icd files naming a library that is not installed are skipped."""
    root = pathlib.Path(sys.prefix if prefix is None else prefix)
    found: List[str] = []
    system = set(_icd_names(pathlib.Path("/etc/OpenCL/vendors")))
    for named in _icd_names(root / "etc" / "OpenCL" / "vendors"):
        if not named:
            continue
        for candidate in (pathlib.Path(named), root / "lib" / pathlib.Path(named).name):
            if candidate.is_absolute() and candidate.is_file():
                if str(candidate) not in system and str(candidate) not in found:
                    found.append(str(candidate))
                break
    return found


def _icd_names(vendors: pathlib.Path) -> List[str]:
    names = []
    for icd in sorted(vendors.glob("*.icd")) if vendors.is_dir() else []:
        try:
            names.append(icd.read_text().strip())
        except (OSError, UnicodeDecodeError):
            continue
    return names


def _register_venv_drivers() -> None:
    """Point the ICD loader at the drivers pip installed here (see venv_icd_libraries), unless
    OCL_ICD_FILENAMES is already set: the loader loads those in addition to /etc's drivers, and
    the self-test processes inherit the variable."""
    if os.environ.get("OCL_ICD_FILENAMES"):
        return
    libraries = venv_icd_libraries()
    if libraries:
        os.environ["OCL_ICD_FILENAMES"] = os.pathsep.join(libraries)


def _import_cl():
    _register_venv_drivers()
    try:
        import pyopencl as cl  # noqa: WPS433 (import on demand: torch-only installs work)
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise OpenCLUnavailable(f"pyopencl is not importable: {exc}") from exc
    return cl


def _native_vector_widths(dev) -> Tuple[int, int]:
    """The device's native float/double vector widths, trusted only as far as its compiler goes.

    PoCL reports the host CPU's widths (16 floats on an AVX-512 CPU) even when its LLVM target
    lacks AVX-512 (pip's PoCL 3.0 builds for "znver3" on Zen 4); LLVM 14 then aborts the whole
    process compiling some 16-wide operations ("Do not know how to scalarize this operator's
    operand"). Its version string names the target CPU: without "avx512" in it, cap at 256 bits.
    """
    wf, wd = int(dev.native_vector_width_float), int(dev.native_vector_width_double)
    version = dev.version.lower()
    if "pocl" in version and "avx512" not in version and ("x86_64" in version or "i386" in version):
        wf, wd = min(wf, 8), min(wd, 4)
    return max(1, wf), max(1, wd)


def _device_limits(dev) -> DeviceLimits:
    cl = _import_cl()
    ext = dev.extensions.split()
    fp64 = "cl_khr_fp64" in ext or getattr(dev, "double_fp_config", 0) != 0
    vwf, vwd = _native_vector_widths(dev)
    return DeviceLimits(
        max_work_group_size=int(dev.max_work_group_size),
        local_mem_size=int(dev.local_mem_size),
        compute_units=int(dev.max_compute_units),
        fp64=bool(fp64),
        fp16="cl_khr_fp16" in ext,
        int64_atomics="cl_khr_int64_base_atomics" in ext,
        host_unified_memory=bool(dev.host_unified_memory),
        is_cpu=bool(dev.type & cl.device_type.CPU),
        vector_width_float=vwf,
        vector_width_double=vwd,
    )


# is_cpu=0 makes kernels take the launch shapes they use on GPUs (a way to test those paths
# on a CPU driver or under Oclgrind); every other key can only make the device smaller.
_LIMIT_FIELDS = {"max_work_group_size": int, "local_mem_size": int, "compute_units": int,
                 "fp64": bool, "fp16": bool, "int64_atomics": bool, "is_cpu": bool,
                 "vector_width_float": int, "vector_width_double": int}


def _apply_limit_overrides(limits: DeviceLimits, spec: str) -> DeviceLimits:
    """Narrow ``limits`` by a ``key=value,...`` spec; a spec may only make the device smaller."""
    changes = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        key, _, value = item.partition("=")
        key = key.strip()
        if key not in _LIMIT_FIELDS or not value:
            raise ValueError(f"VOLSPLAT_CL_LIMITS: expected key=value with key in "
                             f"{sorted(_LIMIT_FIELDS)}, got {item!r}")
        if _LIMIT_FIELDS[key] is bool:
            flag = value.strip().lower() in ("1", "true", "yes", "on")
            changes[key] = flag and getattr(limits, key)
        else:
            changes[key] = min(int(value), getattr(limits, key))
    return dataclasses.replace(limits, **changes)


def _type_name(cl, t: int) -> str:
    names = [n for n, v in (("GPU", cl.device_type.GPU), ("CPU", cl.device_type.CPU),
                            ("ACCELERATOR", cl.device_type.ACCELERATOR)) if t & v]
    return "|".join(names) or "OTHER"


def _enumerate() -> List[Tuple[DeviceInfo, object]]:
    cl = _import_cl()
    try:
        platforms = cl.get_platforms()
    except Exception as exc:  # pyopencl raises LogicError/RuntimeError when no ICD is found
        raise OpenCLUnavailable(f"no OpenCL platform found ({exc})") from exc
    found = []
    for plat in platforms:
        try:
            devices = plat.get_devices()
        except Exception:  # a platform with no devices of any type
            continue
        for dev in devices:
            info = DeviceInfo(index=len(found), platform=plat.name.strip(), name=dev.name.strip(),
                              version=dev.version.strip(), type=_type_name(cl, dev.type),
                              limits=_device_limits(dev), driver=dev.driver_version.strip())
            found.append((info, dev))
    return found


def list_devices() -> List[DeviceInfo]:
    """Every OpenCL device found, numbered as VOLSPLAT_CL_DEVICE takes them ([] when none)."""
    try:
        return [info for info, _ in _enumerate()]
    except OpenCLUnavailable:
        return []


def _is_simulator(info: DeviceInfo) -> bool:
    return "oclgrind" in info.platform.lower() or "oclgrind" in info.name.lower()


def _choose(found, spec: Optional[str]):
    if not found:
        raise OpenCLUnavailable("no OpenCL device found")
    if spec:
        spec = spec.strip()
        if spec.isdigit():
            idx = int(spec)
            if idx >= len(found):
                raise OpenCLUnavailable(f"VOLSPLAT_CL_DEVICE={spec}: only {len(found)} device(s)")
            return found[idx]
        matches = [f for f in found if spec.lower() in f[0].label.lower()]
        if not matches:
            raise OpenCLUnavailable(f"VOLSPLAT_CL_DEVICE={spec!r} matches none of "
                                    f"{[f[0].label for f in found]}")
        return matches[0]
    # A simulator (Oclgrind) is only chosen by name: it is orders of magnitude slower.
    real = [f for f in found if not _is_simulator(f[0])] or found
    gpus = [f for f in real if "GPU" in f[0].type]
    cpus = [f for f in real if "CPU" in f[0].type]
    return (gpus or cpus or real)[0]


def _choose_trusted(found, spec: Optional[str]):
    """(info, device, why): the named device if it passes the self-test, else the fastest that
    does (see volsplat_cl.device_choice); OpenCLUnavailable with the reason otherwise."""
    skip = os.environ.get("VOLSPLAT_CL_SKIP_SELFTEST", "0").strip() not in ("", "0")
    if spec or skip or not found:
        info, dev = _choose(found, spec)
        if skip or _is_simulator(info):
            return info, dev, ("VOLSPLAT_CL_SKIP_SELFTEST=1" if skip else "a simulator, by name")
        verdict = device_choice.verdict(info, find_cl_dir())
        if not verdict.get("trusted"):
            raise OpenCLUnavailable(f"VOLSPLAT_CL_DEVICE={spec}: {info.label} failed the "
                                    f"self-test: {verdict.get('reason')} (volsplat-cl devices "
                                    "--check; VOLSPLAT_CL_SKIP_SELFTEST=1 uses it anyway)")
        return info, dev, f"VOLSPLAT_CL_DEVICE={spec}; it passed the self-test"
    real = [f for f in found if not _is_simulator(f[0])]
    if not real:
        return found[0] + ("the only device found (a simulator)",)
    best, why = device_choice.choose_default([f[0] for f in real], find_cl_dir())
    if best is None:
        raise OpenCLUnavailable(why)
    return best, dict((f[0].index, f[1]) for f in real)[best.index], why


# --------------------------------------------------------------------------------------------
# Buffers


class DeviceArray:
    """A device buffer holding a tensor's worth of data.

    On host-unified devices (CPU OpenCL drivers) the buffer is the torch tensor's own memory
    (CL_MEM_USE_HOST_PTR): no copy in either direction; :meth:`torch` maps the buffer so the
    host view is coherent once the queued kernels finish. On discrete devices the buffer comes
    from the runtime's memory pool and :meth:`torch` copies back.
    """

    def __init__(self, runtime: "Runtime", buf, shape: Tuple[int, ...], dtype: torch.dtype,
                 host: Optional[torch.Tensor]):
        self.runtime = runtime
        self.buf = buf
        self.shape = tuple(int(s) for s in shape)
        self.dtype = dtype
        self.host = host

    @property
    def numel(self) -> int:
        return math.prod(self.shape)

    @property
    def nbytes(self) -> int:
        return self.numel * self.dtype.itemsize

    def torch(self) -> torch.Tensor:
        """The contents as a torch tensor (waits for the queue)."""
        cl = self.runtime.cl
        if self.numel == 0:
            return torch.empty(self.shape, dtype=self.dtype)
        pending = self.runtime._pending_host_tensors()
        if self.host is not None:
            mapped, _ = cl.enqueue_map_buffer(self.runtime.queue, self.buf, cl.map_flags.READ, 0,
                                              (self.nbytes,), np.uint8, is_blocking=True)
            mapped.base.release(self.runtime.queue)
            out = self.host
        else:
            out = torch.empty(self.shape, dtype=self.dtype)
            cl.enqueue_copy(self.runtime.queue, _np_view(out), self.buf, is_blocking=True)
        self.runtime._release_host_tensors(pending)
        return out


def _np_view(t: torch.Tensor) -> np.ndarray:
    if t.dtype not in _TORCH_TO_NUMPY:
        raise TypeError(f"no OpenCL buffer mapping for dtype {t.dtype}")
    return t.detach().numpy()


# --------------------------------------------------------------------------------------------
# Kernel signatures


_INCLUDE = re.compile(r'^[ \t]*#[ \t]*include[ \t]+"([^"]+)"[ \t]*$', re.M)
_KERNEL = re.compile(r"__kernel\s+void\s+(\w+)\s*\(([^)]*)\)")
_QUALIFIERS = {"__global", "global", "const", "__const", "restrict", "__restrict", "volatile"}
_SCALARS = {"char": np.int8, "uchar": np.uint8, "short": np.int16, "ushort": np.uint16,
            "int": np.int32, "uint": np.uint32, "long": np.int64, "ulong": np.uint64,
            "float": np.float32, "double": np.float64}
# the range of each integer type, looked up on every launch (np.iinfo builds an object per call)
_INT_RANGES = {c: (int(np.iinfo(t).min), int(np.iinfo(t).max)) for c, t in _SCALARS.items()
               if np.issubdtype(t, np.integer)}
# torch has no unsigned 32/64-bit type: uint and ulong buffers are int32 and int64 tensors
_BUFFER_DTYPES = {"char": torch.int8, "uchar": torch.uint8, "short": torch.int16,
                  "int": torch.int32, "uint": torch.int32, "long": torch.int64,
                  "ulong": torch.int64, "float": torch.float32, "double": torch.float64}


@dataclasses.dataclass(frozen=True)
class KernelParam:
    """One parameter of a kernel as its source declares it (``type`` may be a real type alias
    such as real_t, resolved per build by :func:`_resolve_type`)."""

    name: str
    type: str
    pointer: bool
    width: int = 1  # lanes of a vector type (int4: 4)


def parse_kernel_signatures(source: str) -> Dict[str, List[KernelParam]]:
    """Every ``__kernel void name(...)`` of a program's source and its parameters."""
    text = re.sub(r"/\*.*?\*/|//[^\n]*", " ", source, flags=re.S)
    found = {}
    for match in _KERNEL.finditer(text):
        params = []
        for decl in filter(None, (d.strip() for d in match.group(2).split(","))):
            if "__local" in decl or decl.startswith("local "):
                raise ValueError(f"kernel {match.group(1)}: __local parameters are not supported "
                                 f"by the launch layer ({decl!r})")
            pointer = "*" in decl
            words = [w for w in re.findall(r"\w+", decl) if w not in _QUALIFIERS]
            ctype, name = words[0], words[-1]
            vec = re.fullmatch(r"([a-z]+?)(2|3|4|8|16)", ctype)
            width = 1
            if vec and vec.group(1) in _SCALARS:
                ctype, width = vec.group(1), int(vec.group(2))
            params.append(KernelParam(name, ctype, pointer, width))
        found[match.group(1)] = params
    return found


def _resolve_type(ctype: str, defines: Dict[str, object]) -> str:
    """A real type alias ``x_t`` (cl/common.h's real_t, voxel.cl's point_t) is double when the
    build defines X_IS_DOUBLE, else float; the kernels' own typedefs follow this convention."""
    if ctype.endswith("_t") and ctype not in _SCALARS:
        return "double" if f"{ctype[:-2].upper()}_IS_DOUBLE" in defines else "float"
    return ctype


class Kernel:
    """A built kernel whose scalar argument types are set once from its declared signature
    (pyopencl's set_scalar_arg_dtypes), and which checks every launch's arguments against it."""

    def __init__(self, runtime: "Runtime", name: str, cl_kernel, params: List[KernelParam],
                 defines: Dict[str, object]):
        self.runtime = runtime
        self.name = name
        self.cl_kernel = cl_kernel
        self.params = [dataclasses.replace(p, type=_resolve_type(p.type, defines))
                       for p in params]
        for p in self.params:
            if p.type not in _SCALARS:
                raise ValueError(f"kernel {name}: parameter {p.name} has type {p.type!r}, "
                                 "which the launch layer does not know")
        self._dtypes = [None if p.pointer else _scalar_dtype(runtime.cl, p) for p in self.params]
        cl_kernel.set_scalar_arg_dtypes(self._dtypes)

    def bind(self, args: Sequence[object]) -> List[object]:
        """The launch arguments as pyopencl takes them; KernelArgumentError (naming the kernel
        and the parameter) where one does not fit."""
        if len(args) != len(self.params):
            raise KernelArgumentError(
                f"kernel {self.name} takes {len(self.params)} arguments "
                f"({', '.join(p.name for p in self.params)}), got {len(args)}")
        return [self._bind_one(p, dtype, a) for p, dtype, a in zip(self.params, self._dtypes, args)]

    def _bind_one(self, p: KernelParam, dtype, value):
        where = f"kernel {self.name}, argument {p.name} ({p.type}{' *' if p.pointer else ''})"
        if p.pointer:
            if value is None:  # a buffer the kernel does not read (its flag argument says so)
                return self.runtime._dummy()
            if not isinstance(value, DeviceArray):
                raise KernelArgumentError(f"{where}: expected a DeviceArray or None, got "
                                          f"{type(value).__name__}")
            if value.dtype != _BUFFER_DTYPES[p.type]:
                raise KernelArgumentError(f"{where}: expected a {_BUFFER_DTYPES[p.type]} buffer, "
                                          f"got {value.dtype}")
            return value.buf
        if isinstance(value, DeviceArray):
            raise KernelArgumentError(f"{where}: expected a number, got a buffer")
        if p.width > 1:
            lanes = np.asarray(value).reshape(-1)
            if lanes.size != p.width:
                raise KernelArgumentError(f"{where}: expected {p.width} values, got {lanes.size}")
            return np.array(tuple(_checked_scalar(where, p.type, v) for v in lanes.tolist()),
                            dtype=dtype)
        return _checked_scalar(where, p.type, value)


def _scalar_dtype(cl, p: KernelParam):
    if p.width == 1:
        return _SCALARS[p.type]
    import pyopencl.cltypes as cltypes
    return getattr(cltypes, f"{p.type}{p.width}")


def _checked_scalar(where: str, ctype: str, value):
    """``value`` if it is a number that ``ctype`` holds exactly (integers) or at all (reals)."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    bounds = _INT_RANGES.get(ctype)
    if bounds is not None:
        if not isinstance(value, numbers.Integral):  # bool included: flag arguments
            raise KernelArgumentError(f"{where}: expected an integer, got {value!r}")
        if not bounds[0] <= int(value) <= bounds[1]:
            raise KernelArgumentError(f"{where}: {int(value)} is outside [{bounds[0]}, "
                                      f"{bounds[1]}]")
        return int(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise KernelArgumentError(f"{where}: expected a real number, got {value!r}")
    return float(value)


def _power_of_two_at_most(n: int) -> int:
    size = 1
    while size * 2 <= n:
        size *= 2
    return size


# --------------------------------------------------------------------------------------------
# The runtime


def find_cl_dir() -> pathlib.Path:
    """Where the .cl sources are: the package copy (wheel) or the checkout's top-level cl/."""
    here = pathlib.Path(__file__).resolve().parent
    for cand in (here / "cl", here.parent / "cl"):
        if (cand / "common.h").is_file():
            return cand
    raise FileNotFoundError(f"OpenCL sources not found next to {here} (looked in cl/ and ../cl/)")


# torch's count of the references to a storage (private API; without it outputs are not pooled)
_storage_use_count = getattr(torch._C, "_storage_Use_Count", None)


class HostOutputPool:
    """Recycled host memory for kernel outputs on host-unified devices.

    A fresh allocation pays its page faults on first touch, inside the kernel that writes it:
    filling 100 MB took 31 ms the first time and 5 ms the second (2-core EPYC), and glibc hands
    blocks over 32 MB back to the system on free, so every call pays again; reusing the voxel
    op's outputs made its forward+backward at 393k points 1.8x faster. Requests of ``MIN_BYTES``
    or more come from blocks kept here, in size classes of 2^(k/4) bytes (at most 19 % unused).
    A block is free again once no tensor uses its storage: its use count is the pool's own
    reference alone (a view holds its base, so views keep it too). Free blocks beyond
    ``max_free_bytes`` are released, largest first."""

    MIN_BYTES = 1 << 20

    def __init__(self, max_free_bytes: int):
        self.max_free_bytes = max_free_bytes
        self._blocks: Dict[int, List[torch.UntypedStorage]] = {}

    @staticmethod
    def _free(block: torch.UntypedStorage) -> bool:
        return _storage_use_count(block._cdata) == 1

    def empty(self, shape: Tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        nbytes = math.prod(shape) * dtype.itemsize
        if nbytes < self.MIN_BYTES or _storage_use_count is None:
            return torch.empty(shape, dtype=dtype)
        size_class = int(np.ceil(4 * np.log2(nbytes)))
        blocks = self._blocks.setdefault(size_class, [])
        block = next((b for b in blocks if self._free(b)), None)
        if block is None:
            capacity = max(nbytes, int(np.ceil(2.0 ** (size_class / 4))))
            block = torch.empty(capacity, dtype=torch.uint8).untyped_storage()
            blocks.append(block)
        out = torch.empty(0, dtype=dtype).set_(block, 0, shape)
        self._trim()
        return out

    def held_bytes(self) -> Tuple[int, int]:
        """(bytes in blocks some tensor uses, bytes in free blocks)."""
        used = free = 0
        for blocks in self._blocks.values():
            for b in blocks:
                if self._free(b):
                    free += b.nbytes()
                else:
                    used += b.nbytes()
        return used, free

    def _trim(self, limit: Optional[int] = None) -> None:
        limit = self.max_free_bytes if limit is None else limit
        free = sorted(((b.nbytes(), c, b) for c, blocks in self._blocks.items()
                       for b in blocks if self._free(b)), key=lambda e: -e[0])
        total = sum(e[0] for e in free)
        for nbytes, size_class, block in free:
            if total <= limit:
                break
            self._blocks[size_class] = [b for b in self._blocks[size_class] if b is not block]
            total -= nbytes

    def free_held(self) -> None:
        """Release every free block."""
        self._trim(0)


class Runtime:
    """One OpenCL context + in-order queue on the chosen device, and its program cache."""

    def __init__(self, info: DeviceInfo, device):
        cl = _import_cl()
        import pyopencl.tools as cl_tools

        self.cl = cl
        self.info = info
        self.device = device
        self.context = cl.Context([device])
        self.queue = cl.CommandQueue(self.context)
        self.limits = _apply_limit_overrides(info.limits, os.environ.get("VOLSPLAT_CL_LIMITS", ""))
        self._pool = cl_tools.MemoryPool(cl_tools.ImmediateAllocator(self.queue))
        # Buffers Oclgrind's uninitialised-value checker can follow (see _allocate).
        self.trackable_buffers = _is_simulator(info)
        self._kept_buffers: List[object] = []
        self._programs: Dict[Tuple[str, Tuple[Tuple[str, str], ...]], object] = {}
        self._kernels: Dict[Tuple[int, str], object] = {}
        self._lock = threading.Lock()
        self.cl_dir = find_cl_dir()
        self.choice_reason = ""  # why get_runtime chose this device (volsplat-cl devices shows it)
        self.synchronous = os.environ.get("VOLSPLAT_CL_SYNC", "0").strip() not in ("", "0")
        self._in_flight: List[torch.Tensor] = []
        host_mb = float(os.environ.get("VOLSPLAT_CL_HOST_POOL_MB", "1024"))
        self.host_pool = HostOutputPool(int(host_mb * 2 ** 20))

    @property
    def device_name(self) -> str:
        return self.info.label

    # ---- dtypes, defines, launch shapes -------------------------------------------------------
    def supports_dtype(self, dtype: torch.dtype) -> bool:
        return dtype != torch.float64 or self.limits.fp64

    def check_dtype(self, dtype: torch.dtype) -> None:
        if not self.supports_dtype(dtype):
            raise DeviceFeatureError(f"OpenCL device {self.device_name!r} has no fp64 "
                                     "(cl_khr_fp64); use float32 or backend='torch'")

    def real_defines(self, dtype: torch.dtype) -> Dict[str, str]:
        """-D flags selecting real_t for a floating dtype (see cl/common.h)."""
        if dtype == torch.float64:
            self.check_dtype(dtype)
            return {"REAL_IS_DOUBLE": "1"}
        if dtype == torch.float32:
            return {}
        raise TypeError(f"kernels run in float32 or float64, got {dtype}")

    def defines(self, dtype: torch.dtype, **specialisation) -> Dict[str, object]:
        """The -D flags of a program build: real_t for ``dtype`` plus the family's own."""
        return dict(self.real_defines(dtype), **specialisation)

    def vector_width(self, dtype: torch.dtype) -> int:
        """Widest vector of ``dtype`` kernels should use: the device's native width (as far as
        its compiler goes, see _native_vector_widths) as a power of two, at most 512 bits."""
        if dtype == torch.float64:
            native, cap = self.limits.vector_width_double, 8
        else:
            native, cap = self.limits.vector_width_float, 16
        return _power_of_two_at_most(min(cap, max(1, int(native))))

    def local_size(self, kernel: "Kernel", cpu: int = 64, gpu: int = 64) -> int:
        """Work-items per group: the largest power of two at most the preferred size for this
        kind of device (``cpu`` or ``gpu``) that the device limits (VOLSPLAT_CL_LIMITS
        included) and the kernel allow. CPU drivers run a group as a loop on one thread, GPUs
        want their usual 64-256. Fixed per kernel, never from the problem size: PoCL compiles
        a kernel once per local size."""
        preferred = cpu if self.limits.is_cpu else gpu
        kernel_cap = kernel.cl_kernel.get_work_group_info(
            self.cl.kernel_work_group_info.WORK_GROUP_SIZE, self.device)
        return _power_of_two_at_most(min(preferred, self.limits.max_work_group_size, kernel_cap))

    # ---- programs ----------------------------------------------------------------------------
    def _source(self, name: str) -> str:
        path = self.cl_dir / f"{name}.cl"
        if not path.is_file():
            raise FileNotFoundError(f"no OpenCL source {path}")
        return self._expand_includes(path, set())

    def _expand_includes(self, path: pathlib.Path, seen: set) -> str:
        """``path``'s text with every ``#include "x.h"`` of a header in cl/ inlined (each header
        once), so the binary cache key covers the headers' text as well."""
        def inline(match):
            header = self.cl_dir / match.group(1)
            if not header.is_file():
                raise FileNotFoundError(f"{path.name}: #include \"{match.group(1)}\" is not a "
                                        f"file in {self.cl_dir}")
            if header in seen:
                return ""
            seen.add(header)
            return self._expand_includes(header, seen)
        return _INCLUDE.sub(inline, path.read_text())

    def program(self, name: str, defines: Optional[Dict[str, object]] = None):
        """Build cl/<name>.cl once per (context, defines); pyopencl's binary cache stays on."""
        key = (name, tuple(sorted((k, str(v)) for k, v in (defines or {}).items())))
        with self._lock:
            prog = self._programs.get(key)
            if prog is not None:
                return prog
            options = ["-cl-fp32-correctly-rounded-divide-sqrt"]
            options += [f"-D{k}={v}" for k, v in key[1]]
            source = self._source(name)
            try:
                prog = self.cl.Program(self.context, source).build(options=options)
            except self.cl.RuntimeError as exc:
                raise KernelBuildError(f"building cl/{name}.cl with {options} failed on "
                                       f"{self.device_name}:\n{exc}") from exc
            prog.volsplat_signatures = parse_kernel_signatures(source)
            self._programs[key] = prog
            return prog

    def kernel(self, name: str, kernel_name: str,
               defines: Optional[Dict[str, object]] = None) -> "Kernel":
        """Kernel ``kernel_name`` of cl/<name>.cl, its arguments typed from its signature."""
        prog = self.program(name, defines)
        kkey = (id(prog), kernel_name)
        k = self._kernels.get(kkey)
        if k is None:
            if kernel_name not in prog.volsplat_signatures:
                raise KeyError(f"cl/{name}.cl has no kernel {kernel_name!r}")
            k = Kernel(self, kernel_name, getattr(prog, kernel_name),
                       prog.volsplat_signatures[kernel_name], defines or {})
            self._kernels[kkey] = k
        return k

    def launch(self, kernel: "Kernel", global_size: Sequence[int],
               local_size: Optional[Sequence[int]], *args) -> None:
        """Enqueue ``kernel``; global sizes are rounded up to the local size (kernels bound-check).

        Buffer parameters take a :class:`DeviceArray` (or None where the kernel does not read
        it), scalar and vector parameters plain numbers: :meth:`Kernel.bind` checks each against
        the kernel's signature. ``local_size=None`` means a fixed 1D-style shape
        (:meth:`local_size` along dim 0), not the driver's choice: PoCL compiles a kernel once
        per local size, so a size that followed the problem size would recompile for every new
        input size."""
        bound = kernel.bind(args)
        if any(g == 0 for g in global_size):
            return
        if local_size is None:
            local_size = (self.local_size(kernel),) + (1,) * (len(global_size) - 1)
        global_size = [round_up(g, l) for g, l in zip(global_size, local_size)]
        kernel.cl_kernel(self.queue, tuple(int(g) for g in global_size),
                         tuple(int(l) for l in local_size), *bound)
        if self.synchronous:
            self.finish()

    # ---- buffers -----------------------------------------------------------------------------
    def upload(self, t: torch.Tensor) -> DeviceArray:
        """A device view of a host tensor (zero-copy on host-unified devices); kernels may
        write it."""
        t = t.detach()
        if t.dtype == torch.bool:
            t = t.to(torch.uint8)
        t = t.contiguous()
        cl = self.cl
        if t.numel() == 0:
            return DeviceArray(self, self._dummy(), t.shape, t.dtype, t)
        # The queue may read ``t`` after the caller has dropped it (a temporary such as
        # ``x.contiguous()``): it stays referenced until the next sync point.
        self._in_flight.append(t)
        if self.limits.host_unified_memory:
            # READ_WRITE even for inputs: Intel's CPU runtime copies a READ_ONLY buffer whose host
            # pointer is not 128-byte aligned (torch aligns to 64), 18 ms per 12.8 MB
            buf = cl.Buffer(self.context, cl.mem_flags.READ_WRITE | cl.mem_flags.USE_HOST_PTR,
                            hostbuf=_np_view(t))
            return DeviceArray(self, buf, t.shape, t.dtype, t)
        buf = self._allocate(t.numel() * t.element_size())
        cl.enqueue_copy(self.queue, buf, _np_view(t), is_blocking=False)
        return DeviceArray(self, buf, t.shape, t.dtype, None)

    def empty(self, shape: Sequence[int], dtype: torch.dtype) -> DeviceArray:
        shape = tuple(int(s) for s in shape)
        n = math.prod(shape)
        if n == 0:
            return DeviceArray(self, self._dummy(), shape, dtype, torch.empty(shape, dtype=dtype))
        if self.limits.host_unified_memory:
            host = self.host_pool.empty(shape, dtype)
            self._in_flight.append(host)  # kernels may still write it after the caller drops it
            buf = self.cl.Buffer(self.context,
                                 self.cl.mem_flags.READ_WRITE | self.cl.mem_flags.USE_HOST_PTR,
                                 hostbuf=_np_view(host))
            return DeviceArray(self, buf, shape, dtype, host)
        return DeviceArray(self, self._allocate(n * dtype.itemsize), shape, dtype, None)

    def scratch(self, shape: Sequence[int], dtype: torch.dtype) -> DeviceArray:
        """A device-only temporary from the pool (never read back by the host)."""
        shape = tuple(int(s) for s in shape)
        n = max(1, math.prod(shape))
        return DeviceArray(self, self._allocate(n * dtype.itemsize), shape, dtype, None)

    def zeros(self, shape: Sequence[int], dtype: torch.dtype) -> DeviceArray:
        arr = self.empty(shape, dtype)
        if arr.numel and arr.host is None and self.trackable_buffers:
            # One host store from offset 0, which Oclgrind records (see _allocate).
            self.cl.enqueue_copy(self.queue, arr.buf, np.zeros(arr.nbytes, np.uint8),
                                 is_blocking=True)
        elif arr.numel and arr.host is None:
            self.cl.enqueue_fill_buffer(self.queue, arr.buf, np.zeros(1, np.uint8), 0, arr.nbytes)
        elif arr.host is not None:
            arr.host.zero_()
        return arr

    def _allocate(self, nbytes: int):
        """A pooled device buffer of at least ``nbytes``, in whole 128-byte blocks (the widest
        vector load a kernel may issue at the end of a buffer stays inside it).

        On Oclgrind every buffer is a fresh one, kept until the runtime goes. Its uninitialised-
        value checker (21.10) keys its shadow state by buffer slot and, on every store from the
        host side (write, copy, each element of a fill), replaces the slot's whole shadow by one
        as long as that store; nor does it forget the shadow when a buffer is released and its
        slot reused. A pooled buffer that once took a shorter upload, or any filled buffer, so
        reads as uninitialised after a kernel has written all of it, and a recycled slot hides
        real uninitialised reads. tests/oclgrind_shadow_repro.py shows each case in plain
        pyopencl.
        """
        nbytes = round_up(max(1, nbytes), 128)
        if self.trackable_buffers:
            buf = self.cl.Buffer(self.context, self.cl.mem_flags.READ_WRITE, nbytes)
            self._kept_buffers.append(buf)
            return buf
        return self._pool.allocate(nbytes)

    def _dummy(self):
        # Kernels never touch a buffer of zero elements, but OpenCL needs a valid object.
        if not hasattr(self, "_dummy_buf"):
            self._dummy_buf = self.cl.Buffer(self.context, self.cl.mem_flags.READ_WRITE, 64)
        return self._dummy_buf

    def finish(self) -> None:
        pending = self._pending_host_tensors()
        self.queue.finish()
        self._release_host_tensors(pending)

    # Host tensors that queued commands read or write (zero-copy buffers, non-blocking
    # uploads). A blocking call waits for every command queued before it, so the tensors that
    # were pending when it was issued can then be let go.
    def _pending_host_tensors(self) -> int:
        return len(self._in_flight)

    def _release_host_tensors(self, count: int) -> None:
        del self._in_flight[:count]


def round_up(n: int, m: int) -> int:
    return ((int(n) + m - 1) // m) * m


_runtime: Optional[Runtime] = None
_runtime_error: Optional[OpenCLUnavailable] = None
_runtime_lock = threading.Lock()


def get_runtime() -> Runtime:
    """The process-wide runtime on the chosen device; raises OpenCLUnavailable if there is none."""
    global _runtime, _runtime_error
    with _runtime_lock:
        if _runtime is not None:
            return _runtime
        if _runtime_error is not None:
            raise _runtime_error
        try:
            info, dev, why = _choose_trusted(_enumerate(), os.environ.get("VOLSPLAT_CL_DEVICE"))
            _runtime = Runtime(info, dev)
            _runtime.choice_reason = why
        except OpenCLUnavailable as exc:
            _runtime_error = exc
            raise
        except Exception as exc:  # a broken driver must not crash "auto" callers
            _runtime_error = OpenCLUnavailable(f"OpenCL initialisation failed: {exc}")
            raise _runtime_error from exc
        return _runtime


def opencl_available() -> bool:
    try:
        get_runtime()
        return True
    except OpenCLUnavailable:
        return False


def reset_runtime() -> None:
    """Forget the runtime (and the fallback warnings) so the environment is read again."""
    global _runtime, _runtime_error
    with _runtime_lock:
        _runtime = None
        _runtime_error = None
    _warned.clear()
