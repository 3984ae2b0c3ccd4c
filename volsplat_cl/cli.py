"""The `volsplat-cl` command."""
from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional


def _cmd_devices(args: argparse.Namespace) -> int:
    from . import runtime

    devices = runtime.list_devices()
    oclgrind = runtime.OCLGRIND_ICD
    if os.path.exists(oclgrind) and not any(runtime._is_simulator(d) for d in devices):
        # Debian's package registers no ICD file: the simulator is opt-in per process.
        print(f"Oclgrind is installed but not enabled: OCL_ICD_FILENAMES={oclgrind} "
              "VOLSPLAT_CL_DEVICE=oclgrind volsplat-cl ... runs on it")
    if not devices:
        print("no OpenCL platform/device found; ops run on the torch backend")
        return 0
    try:
        chosen = runtime.get_runtime().info.index
    except runtime.OpenCLUnavailable as exc:
        chosen = None
        print(f"no device chosen: {exc}")
    for d in devices:
        lim = d.limits
        mark = "*" if d.index == chosen else " "
        print(f"{mark} [{d.index}] {d.platform}: {d.name}")
        print(f"      type {d.type}, {d.version}, compute units {lim.compute_units}, "
              f"max work-group {lim.max_work_group_size}, local mem {lim.local_mem_size // 1024} KiB")
        print(f"      fp64 {'yes' if lim.fp64 else 'no'}, fp16 {'yes' if lim.fp16 else 'no'}, "
              f"int64 atomics {'yes' if lim.int64_atomics else 'no'}, "
              f"host-unified memory {'yes' if lim.host_unified_memory else 'no'}")
    if chosen is not None:
        rt = runtime.get_runtime()
        print(f"chosen: [{chosen}] {rt.device_name} (VOLSPLAT_CL_DEVICE="
              f"{os.environ.get('VOLSPLAT_CL_DEVICE', '<unset>')})")
        if rt.limits != rt.info.limits:
            print(f"limits narrowed by VOLSPLAT_CL_LIMITS: {rt.limits}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="volsplat-cl", description=__doc__)
    parser.add_argument("--backend", choices=["auto", "opencl", "torch"], default=None,
                        help="kernel backend (default: $VOLSPLAT_BACKEND or auto)")
    parser.add_argument("--device", default=None,
                        help="OpenCL device index or name substring (default: $VOLSPLAT_CL_DEVICE)")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("devices", help="list OpenCL platforms/devices and the chosen one")
    p.set_defaults(func=_cmd_devices)
    # Sub-commands with parsers of their own take the rest of the command line verbatim.
    for name, helptext in (("train", "train VolSplat (torchrun for several processes)"),
                           ("make-data", "render synthetic RealEstate10K-format scenes")):
        p = sub.add_parser(name, help=helptext, add_help=False)
        p.set_defaults(func=_DELEGATES[name], delegate=True)
    from . import bench, stress
    p = sub.add_parser("bench", help="kernel and pipeline benchmarks: run time against error")
    bench.add_arguments(p)
    p.set_defaults(func=bench.main_from_args)
    p = sub.add_parser("stress", help="every kernel under adversarial inputs, vs fp64")
    stress.add_arguments(p)
    p.set_defaults(func=stress.main_from_args)
    return parser


def _cmd_train(args: argparse.Namespace) -> int:
    from .train import train_main
    return train_main(args.rest)


def _cmd_make_data(args: argparse.Namespace) -> int:
    from .data import make_data_main
    return make_data_main(args.rest)


_DELEGATES = {"train": _cmd_train, "make-data": _cmd_make_data}


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    # Delegated sub-commands parse their own options (all that follows the sub-command name).
    args, rest = parser.parse_known_args(argv)
    if getattr(args, "delegate", False):
        args.rest = rest
    elif rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    # Global options become the environment the runtime reads, before it first starts.
    if args.backend:
        os.environ["VOLSPLAT_BACKEND"] = args.backend
    if args.device is not None:
        os.environ["VOLSPLAT_CL_DEVICE"] = args.device
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
