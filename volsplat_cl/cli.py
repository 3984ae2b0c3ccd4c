"""The `volsplat-cl` command."""
from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

from . import runtime
from .arguments import USER_ERRORS, ArgumentParser, image_size, model_overrides_option
from .checkpoint import TRUSTED_FOR_CONVERSION
from .host_memory import retain_freed_host_memory


def _cmd_devices(args: argparse.Namespace) -> int:
    from . import device_choice, runtime

    devices = runtime.list_devices()
    oclgrind = runtime.OCLGRIND_ICD
    if os.path.exists(oclgrind) and not any(runtime._is_simulator(d) for d in devices):
        # Debian's package registers no ICD file: the simulator is opt-in per process.
        print(f"Oclgrind is installed but not enabled: OCL_ICD_FILENAMES={oclgrind} "
              "VOLSPLAT_CL_DEVICE=oclgrind volsplat-cl ... runs on it")
    if not devices:
        print("no OpenCL platform/device found; ops run on the torch backend")
        return 0
    cl_dir = runtime.find_cl_dir()
    checked = {}  # device index -> the fresh verdict
    if args.check:
        spec = os.environ.get("VOLSPLAT_CL_DEVICE")
        real = [d for d in devices if not runtime._is_simulator(d)]
        try:
            targets = [runtime._choose([(d, None) for d in devices], spec)[0]] if spec else real
        except runtime.OpenCLUnavailable as exc:  # --device names no device
            print(f"volsplat-cl devices: error: {exc}", file=sys.stderr)
            return 2
        for d in targets:
            print(f"checking [{d.index}] {d.label} ...", flush=True)
            checked[d.index] = device_choice.run_selftest(d, cl_dir)
            _print_checks(checked[d.index])
    try:
        rt = runtime.get_runtime()
        chosen = rt.info.index
    except runtime.OpenCLUnavailable as exc:
        rt, chosen = None, None
        print(f"no device chosen: {exc}")
    for d in devices:
        lim = d.limits
        mark = "*" if d.index == chosen else " "
        print(f"{mark} [{d.index}] {d.platform}: {d.name}")
        print(f"      type {d.type}, {d.version}, driver {d.driver}, compute units "
              f"{lim.compute_units}, max work-group {lim.max_work_group_size}, local mem "
              f"{lim.local_mem_size // 1024} KiB")
        print(f"      fp64 {'yes' if lim.fp64 else 'no'}, fp16 {'yes' if lim.fp16 else 'no'}, "
              f"int64 atomics {'yes' if lim.int64_atomics else 'no'}, "
              f"host-unified memory {'yes' if lim.host_unified_memory else 'no'}")
        verdict = checked.get(d.index) or device_choice.cached_verdict(d, cl_dir,
                                                                       retake_busy=False)
        print(f"      self-test: {_verdict_line(verdict, d)}")
    if rt is not None:
        print(f"chosen: [{chosen}] {rt.device_name}: {rt.choice_reason}")
        if rt.limits != rt.info.limits:
            print(f"limits narrowed by VOLSPLAT_CL_LIMITS: {rt.limits}")
    return 0 if all(v.get("trusted") for v in checked.values()) else 1


def _verdict_line(verdict, device) -> str:
    from . import device_choice

    if runtime._is_simulator(device):
        return "not run (a simulator)"
    if verdict is None:
        return "not run yet for this driver and these kernels (volsplat-cl devices --check)"
    if verdict.get("trusted"):
        busy = (f", on a busy machine (load {float(verdict['load_per_cpu']):.2f} per CPU): "
                "re-taken when it is quiet" if device_choice.calibrated_busy(verdict) else "")
        return (f"trustworthy ({verdict.get('reason')}; calibration "
                f"{float(verdict.get('calibration_ms') or 0):.1f} ms, "
                f"{float(verdict.get('speedup') or 0):.2f}x the torch reference: sparse conv "
                f"{float(verdict.get('sparse_conv_speedup') or 0):.2f}x, cost volume "
                f"{float(verdict.get('cost_volume_speedup') or 0):.2f}x{busy})")
    return f"NOT trustworthy: {verdict.get('reason')}"


def _print_checks(verdict) -> None:
    """One line per check with its max errors (relative to the largest fp64 value)."""
    for row in verdict.get("cases", []):
        errors = "".join(f", {what} {row[key]:.2g} (tol {row[tol]:g})"
                         for what, key, tol in (("values", "fwd_rel_err", "fwd_tol"),
                                                ("gradients", "bwd_rel_err", "bwd_tol"))
                         if key in row)
        note = f": {row['error']}" if row.get("error") else ""
        print(f"    {'ok  ' if row['ok'] else 'FAIL'} {row['family']}/{row['case']}{errors}{note}")
    verdict_text = "trustworthy" if verdict.get("trusted") else "NOT trustworthy"
    print(f"  -> {verdict_text}: {verdict.get('reason')}")


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="volsplat-cl", description=__doc__)
    parser.add_argument("--backend", choices=runtime.BACKENDS, default=None,
                        help="kernel backend (default: $VOLSPLAT_BACKEND or auto)")
    parser.add_argument("--device", default=None,
                        help="OpenCL device index or name substring (default: $VOLSPLAT_CL_DEVICE)")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("devices", help="list OpenCL platforms/devices and the chosen one")
    p.add_argument("--check", action="store_true",
                   help="self-test every device (or the one --device names) against the torch "
                        "references, values and gradients; exit status 1 if one is not "
                        "trustworthy")
    p.set_defaults(func=_cmd_devices)
    # Sub-commands with parsers of their own take the rest of the command line verbatim.
    for name, helptext in (("train", "train VolSplat (torchrun for several processes)"),
                           ("make-data", "render synthetic RealEstate10K-format scenes")):
        p = sub.add_parser(name, help=helptext, add_help=False)
        p.set_defaults(func=_DELEGATES[name], delegate=True)
    _add_inference_commands(sub)
    p = sub.add_parser("convert-checkpoint", help="rewrite a checkpoint of an earlier "
                       "volsplat-cl (numpy RNG state) as plain data",
                       description="Rewrite SRC as plain data at DST. Trusts in SRC only "
                       f"{TRUSTED_FOR_CONVERSION}: any other object is refused, so no code "
                       "in SRC runs.")
    p.add_argument("src", help="the checkpoint to convert")
    p.add_argument("dst", help="where to write the plain-data checkpoint")
    p.set_defaults(func=_cmd_convert_checkpoint)
    from . import bench, stress
    p = sub.add_parser("bench", help="kernel and pipeline benchmarks: run time against error")
    bench.add_arguments(p)
    p.set_defaults(func=bench.main_from_args)
    p = sub.add_parser("stress", help="every kernel under adversarial inputs, vs fp64")
    stress.add_arguments(p)
    p.set_defaults(func=stress.main_from_args)
    return parser


def _backend_options(p: argparse.ArgumentParser) -> None:
    """--backend/--device after the sub-command too (SUPPRESS: an absent option leaves the
    value given before the sub-command in place)."""
    p.add_argument("--backend", choices=runtime.BACKENDS, default=argparse.SUPPRESS,
                   help="kernel backend (default: $VOLSPLAT_BACKEND or auto)")
    p.add_argument("--device", default=argparse.SUPPRESS,
                   help="OpenCL device index or name substring (default: $VOLSPLAT_CL_DEVICE)")


def _checkpoint_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=None,
                   help="a checkpoint of `volsplat-cl train` (default: the shipped one)")


def _video_frames(text: str) -> int:
    try:
        frames = int(text)
    except ValueError:
        frames = 0
    if frames < 2:
        raise argparse.ArgumentTypeError(f"expected an integer >= 2 (frames), got {text!r}")
    return frames


def _add_inference_commands(sub) -> None:
    p = sub.add_parser("demo", help="reconstruct the bundled test scene with the shipped "
                       "checkpoint: PLY, target renders, fly-through video, metrics")
    _backend_options(p)
    _checkpoint_option(p)
    p.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")
    p.add_argument("--data", default=None, help="dataset directory (default: the packaged test split)")
    p.add_argument("--context-views", type=int, choices=[2, 6], default=2,
                   help="context views (the index evaluation_index_ctxN.json; default 2)")
    p.add_argument("--scene", default=None, help="scene key (default: the index's first)")
    p.add_argument("--video-frames", type=_video_frames, default=48,
                   help="frames of the fly-through video (default 48)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("reconstruct", help="images (posed, or poses estimated) -> scene.ply "
                       "(3DGS layout)")
    _backend_options(p)
    _checkpoint_option(p)
    p.add_argument("--images", nargs="+", required=True, help="two or more image files")
    p.add_argument("--cameras", default=None,
                   help="cameras.json (per image K in pixels and world-to-camera 4x4 viewmat, "
                   "OpenCV axes), a COLMAP model directory (text or binary) or a nerfstudio / "
                   "instant-ngp transforms.json; without it intrinsics and poses are estimated "
                   "from the images (3+ images need pycolmap: pip install 'volsplat-cl[poses]') "
                   "and written to cameras.json beside --out")
    p.add_argument("--focal", type=float, default=None,
                   help="with pose estimation: the focal length in pixels of the images as "
                   "given (default: estimated)")
    p.add_argument("--out", required=True, help="output PLY path")
    p.add_argument("--near", type=float, default=None,
                   help="nearest depth in scene units (default: from the scene's triangulated "
                   "features and the checkpoint's trained range)")
    p.add_argument("--far", type=float, default=None, help="farthest depth (default: as --near)")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="voxel edge in scene units (default: the checkpoint's, in the scene's "
                   "units after normalising its median depth)")
    p.add_argument("--size", type=image_size, default=None,
                   help="resize the images to N or HxW first, K with them (default: the "
                   "checkpoint's training size)")
    p.add_argument("--native-size", action="store_true",
                   help="keep the images' own size (H and W multiples of 4)")
    model_overrides_option(p)
    p.set_defaults(func=_cmd_reconstruct)

    p = sub.add_parser("render", help="render a 3DGS PLY into cameras: PNGs and an optional video")
    _backend_options(p)
    p.add_argument("ply", help="a 3DGS PLY (INRIA layout)")
    p.add_argument("--cameras", required=True,
                   help="cameras.json, a COLMAP model directory (text or binary) or a "
                   "transforms.json (nerfstudio / instant-ngp)")
    p.add_argument("--out", required=True, help="output directory for the PNGs")
    p.add_argument("--size", type=image_size, default=None,
                   help="image size N or HxW (default: each camera's width/height)")
    p.add_argument("--video", default=None,
                   help="also write a fly-through MP4 along the cameras to this path")
    p.add_argument("--video-frames", type=_video_frames, default=48,
                   help="frames of the fly-through video (default 48)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser("eval", help="metrics per scene of an evaluation index, JSON + markdown")
    _backend_options(p)
    _checkpoint_option(p)
    p.add_argument("--data", default=None, help="dataset directory (default: the packaged test split)")
    p.add_argument("--index", default=None,
                   help="evaluation index JSON (default: DATA/evaluation_index_ctx2.json)")
    p.add_argument("--out", default=None, help="directory for metrics.json and metrics.md")
    p.add_argument("--size", type=image_size, default=None,
                   help="image size N or HxW (default: the checkpoint's training size)")
    p.add_argument("--near", type=float, default=None,
                   help="nearest depth of the cost volume, scene units (default: the "
                   "checkpoint's)")
    p.add_argument("--far", type=float, default=None,
                   help="farthest depth of the cost volume (default: the checkpoint's)")
    p.add_argument("--lpips-net", choices=["vgg", "alex"], default="vgg",
                   help="LPIPS network of the metric (default vgg)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    model_overrides_option(p)
    p.set_defaults(func=_cmd_eval)

    from . import stereo_eval
    p = sub.add_parser("stereo-eval", help="zero-shot depth on a rectified stereo pair with "
                       "known calibration, beside a no-learning patch matcher")
    _backend_options(p)
    stereo_eval.build_parser(p)
    p.set_defaults(func=_cmd_stereo_eval)


def _fmt_metric(v, spec: str) -> str:
    return "n/a (no LPIPS weights: python tools/fetch_lpips_weights.py)" if v is None \
        else format(v, spec)


def _cmd_demo(args: argparse.Namespace) -> int:
    from .inference import DemoConfig, demo

    s = demo(DemoConfig(out=args.out, checkpoint=args.checkpoint, data=args.data,
                        context_views=args.context_views, scene=args.scene,
                        video_frames=args.video_frames, backend=args.backend,
                        progress=not args.quiet))
    h, w = s["image_size"]
    print(f"scene {s['scene']}: {s['context_views']} context views at {h}x{w} "
          f"-> {s['gaussians']} Gaussians (from {s['pixels_in_context']} context pixels)")
    print(f"targets ({len(s['files']['targets'])} views): PSNR {s['psnr']:.2f} dB, "
          f"SSIM {s['ssim']:.4f}, LPIPS ({s['lpips_net']}) {_fmt_metric(s['lpips'], '.4f')}")
    print("time per stage:")
    print(s["timer"].table())
    print(f"wrote {s['files']['ply']}")
    print(f"      {os.path.dirname(s['files']['targets'][0])}/ (target_XX.png, "
          "target_XX_vs_gt.png: ground truth | render)")
    print(f"      {s['files']['video']}")
    print(f"      {os.path.join(args.out, 'summary.json')}")
    return 0


def _cmd_reconstruct(args: argparse.Namespace) -> int:
    import torch

    from .inference import (StageTimer, choose_scene_units, load_model, load_posed_images,
                            reconstruct_in_units, resize_views)
    from .io import atomic_output, cameras_json_entries, image_size_of, read_image, write_json
    from .poses import estimate_cameras

    timer = StageTimer()
    with timer("load checkpoint"):
        loaded = load_model(args.checkpoint, args.model_overrides)
    estimated = None
    if args.cameras is None:
        with timer("estimate poses"):
            estimated = estimate_cameras(args.images, focal=args.focal)
        loaded_images = [read_image(p) for p in args.images]
        image_size_of(loaded_images)  # one size, else a one-line error
        images = torch.stack(loaded_images)
        Ks, viewmats = estimated.Ks, estimated.viewmats
        print(f"poses: {len(args.images)} of {len(args.images)} cameras registered "
              f"({estimated.method}), mean reprojection error "
              f"{estimated.reprojection_error:.3f} px, focal {float(Ks[0, 0, 0]):.1f} px "
              f"({estimated.focal_source}), {estimated.points.shape[0]} scene points")
    else:
        if args.focal is not None:
            raise ValueError("--focal applies to pose estimation only (no --cameras)")
        with timer("load images"):
            images, Ks, viewmats = load_posed_images(args.images, args.cameras)
    h0, w0 = images.shape[-2:]
    size = None if args.native_size else (args.size or loaded.image_size)
    images_in, Ks_in = resize_views(images, Ks.float(), size)
    with timer("scene units"):
        units = choose_scene_units(loaded, images, Ks, viewmats,
                                   None if estimated is None else estimated.points.numpy(),
                                   near=args.near, far=args.far, voxel_size=args.voxel_size,
                                   model_size=images_in.shape[-2:])
    print(units.describe())
    cap = loaded.model.lifter.cfg.voxel_footprints
    if cap and loaded.model.head.voxel_aligned and not units.voxel_size_given:
        print(f"voxel edge at most {cap:g} median pixel footprints of the predicted depth "
              f"(lift.voxel_footprints; --voxel-size gives an edge without this cap)")
    g = reconstruct_in_units(loaded.model, images_in, Ks_in, viewmats, units, timer=timer,
                             backend=args.backend)
    with timer("export PLY"):
        cameras_path = os.path.join(os.path.dirname(os.path.abspath(args.out)), "cameras.json")
        # both files appear together or not at all
        with atomic_output(args.out, ".ply") as tmp_ply:
            g.save_ply(tmp_ply)
            if estimated is not None:
                write_json(cameras_path, cameras_json_entries(
                    args.images, estimated.Ks, estimated.viewmats, w0, h0))
    h, w = images_in.shape[-2:]
    print(f"{len(args.images)} views at {h}x{w} -> {g.num} Gaussians")
    print(timer.table())
    print(f"wrote {args.out}")
    if estimated is not None:
        print(f"      {cameras_path} (the estimated cameras, for `volsplat-cl render`)")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    import torch

    from .inference import load_cameras, render_fly_through, render_views
    from .io import save_image, save_video
    from .model.gaussians import Gaussians

    if not os.path.isfile(args.ply):
        raise FileNotFoundError(f"PLY {args.ply} does not exist")
    g = Gaussians.load_ply(args.ply)
    cams = load_cameras(args.cameras)
    if args.size is not None:
        h, w = args.size
    else:
        sizes = {(c.get("height"), c.get("width")) for c in cams}
        if len(sizes) != 1 or None in sizes.pop():
            raise ValueError(f"--cameras {args.cameras}: cameras give no single width/height; "
                             "pass --size HxW")
        h, w = cams[0]["height"], cams[0]["width"]
    viewmats = torch.stack([c["viewmat"] for c in cams])
    Ks = torch.stack([c["K"] for c in cams])
    images = render_views(g, viewmats, Ks, h, w, backend=args.backend,
                          progress=None if args.quiet else "render")
    for i, (img, cam) in enumerate(zip(images, cams)):
        stem = os.path.splitext(os.path.basename(str(cam["image"])))[0] if cam.get("image") \
            else f"view_{i:04d}"
        save_image(os.path.join(args.out, stem + ".png"), img)
    print(f"{g.num} Gaussians -> {len(cams)} images of {h}x{w} in {args.out}")
    if args.video:
        frames = render_fly_through(g, viewmats, Ks[0], h, w, args.video_frames,
                                    backend=args.backend, progress=None if args.quiet else "video")
        save_video(args.video, list(frames))
        print(f"wrote {args.video} ({args.video_frames} frames)")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from .data import packaged_test_split
    from .inference import evaluate, load_model, metrics_markdown, save_eval

    data = args.data or str(packaged_test_split())
    index = args.index or os.path.join(data, "evaluation_index_ctx2.json")
    loaded = load_model(args.checkpoint, args.model_overrides)
    result = evaluate(loaded, data, index, image_size=args.size, near=args.near, far=args.far,
                      lpips_net=args.lpips_net, backend=args.backend, progress=not args.quiet)
    print(metrics_markdown(result))
    if result["skipped"]:
        print(f"skipped: {result['skipped']}")
    if args.out:
        paths = save_eval(result, args.out)
        print(f"wrote {paths['json']} and {paths['markdown']}")
    return 0


def _cmd_stereo_eval(args: argparse.Namespace) -> int:
    from . import stereo_eval
    result = stereo_eval.run(args, backend=args.backend)
    print(stereo_eval.table(result))
    if args.out:
        print(f"wrote {args.out}/stereo_eval.json and {args.out}/depth.png")
    return 0


def _cmd_convert_checkpoint(args: argparse.Namespace) -> int:
    from .checkpoint import convert_checkpoint

    converted = convert_checkpoint(args.src, args.dst)
    print(f"wrote {args.dst} (trusted in {args.src}: {TRUSTED_FOR_CONVERSION}; converted: "
          f"{', '.join(converted) or 'nothing, it was plain data already'})")
    return 0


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
    try:
        retain_freed_host_memory()
        return int(args.func(args) or 0)
    except USER_ERRORS as exc:
        # Bad input: one line naming what was wrong, no traceback.
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"volsplat-cl {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
