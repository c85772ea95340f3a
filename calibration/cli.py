"""``hil calibrate camera|arena|robots|markers``: the command line of the
calibration package (hooked into ``hil`` by :func:`add_calibrate_parser`).

Every command checks its input first and writes nothing when it fails (exit
status 2, one clear message on stderr)."""
from __future__ import annotations

import glob
import math
from pathlib import Path

from hil.limits import BOARD_DICTIONARY, robot_names
from hil.cli_args import MAX_ROBOTS, MAX_SEED, SEED, id_list, number

from .errors import CalibrationError

__all__ = ["add_calibrate_parser"]

DEFAULT_DIR = Path("out/calibration")


# ------------------------------------------------------------------ helpers
def _board(args):
    from .board import BoardSpec
    try:
        nx, ny = (int(v) for v in args.squares.lower().split("x"))
    except ValueError:
        raise CalibrationError(f"--squares must look like 9x6, got {args.squares!r}") from None
    try:
        return BoardSpec(nx, ny, args.square_mm / 1000, args.marker_mm / 1000,
                         args.dictionary or BOARD_DICTIONARY, args.legacy)
    except ValueError as e:
        raise CalibrationError(str(e)) from None


def _expand(patterns) -> list[str]:
    files = []
    for p in patterns:
        hits = sorted(glob.glob(p))
        files += hits if hits else [p]
    missing = [f for f in files if not Path(f).exists()]
    if missing:
        raise CalibrationError(f"image file(s) not found: {', '.join(missing[:5])}")
    return files


def _intrinsics(path, what: str = "--camera"):
    """Camera intrinsics from ``path``; a missing or unreadable file is a CalibrationError."""
    from .lab_config import read_camera_file
    return read_camera_file(path, what, "intrinsics")


def _virtual_camera(arena=(2.0, 2.0), floor_markers=None, seed=0):
    from hil.camera_tracking import virtual_camera
    return virtual_camera(arena, seed=seed, supersample=4, corner_markers=floor_markers)


def _hold_devices(cfg=None, what: str = "", camera: str | None = None):
    """Take the lock of every device this command opens (the lab's robots and
    pose input, or one camera) until the command ends; a device another
    process holds is a CalibrationError naming it and the holder's PID."""
    from hil.device_lock import Device, DeviceLockError, DeviceLocks, camera_device, lab_devices
    devices = lab_devices(cfg) if cfg is not None else []
    key = camera_device(camera) if camera is not None else None
    if key is not None:
        devices.append(Device(key, f"camera {camera}"))
    try:
        _HELD.append(DeviceLocks().acquire(devices))
    except DeviceLockError as e:
        raise CalibrationError(f"{what}{e}") from None


_HELD: list = []          # device locks this command took (released when it ends)


def _releasing_devices(fn):
    """A command that lets go of the devices it took when it ends, however it ends
    (an in-process caller can run it again)."""
    import functools

    @functools.wraps(fn)
    def run(args):
        try:
            return fn(args)
        finally:
            while _HELD:
                _HELD.pop().release()
    return run


# ------------------------------------------------------------------- camera
@_releasing_devices
def cmd_camera(args) -> int:
    from .camera import calibrate_images, calibrate_views, save_result
    spec = _board(args)
    truth = None
    if args.virtual:
        from hil.progress import progress_bar
        from .board import detect_board
        from .board_render import BoardRenderer, calibration_poses
        cam = _virtual_camera(seed=args.seed)
        truth = cam.intrinsics
        r = BoardRenderer(cam, spec)
        poses = calibration_poses(spec, cam.K, cam.image_size, n=args.virtual, seed=args.seed,
                                  max_tilt_deg=35)
        views, rejected = [], []
        for k, (rv, tv) in enumerate(progress_bar(poses, desc="render + detect", unit="view")):
            img = r.render(rv, tv)
            if args.save_views:  # board images to upload or reuse (POST /calibrations/images)
                Path(args.save_views).mkdir(parents=True, exist_ok=True)
                import cv2
                cv2.imwrite(str(Path(args.save_views) / f"virtual{k:02d}.png"), img)
            v = detect_board(img, spec, name=f"virtual{k:02d}")
            (views.append(v) if v else rejected.append(f"virtual{k:02d}"))
        result = calibrate_views(views, cam.image_size, min_views=args.min_views, rejected_images=rejected)
    elif args.live is not None:
        from .capture import capture_views
        _hold_devices(camera=str(args.live))
        src = int(args.live) if str(args.live).isdigit() else args.live
        views, _, cov = capture_views(src, spec, n_views=args.views, out_dir=args.save_views,
                                      preview_path=Path(args.out).with_name("capture_preview.png"))
        if cov is None:
            raise CalibrationError(f"no frames from camera {args.live!r}")
        result = calibrate_views(views, cov.image_size, min_views=args.min_views)
    elif args.images:
        result = calibrate_images(_expand(args.images), spec, min_views=args.min_views, progress=True)
    else:
        raise CalibrationError("give --images FILES, --live SOURCE or --virtual N")
    print(result.report())
    if truth is not None:
        K, Kt = result.intrinsics.K, truth.K
        print(f"  vs ground truth: fx {100 * (K[0, 0] / Kt[0, 0] - 1):+.3f} %, fy {100 * (K[1, 1] / Kt[1, 1] - 1):+.3f} %, "
              f"cx {K[0, 2] - Kt[0, 2]:+.2f} px, cy {K[1, 2] - Kt[1, 2]:+.2f} px")
    paths = save_result(result, args.out, plot=not args.no_plot)
    if args.config:
        from .lab_config import update_config
        update_config(args.config, "camera", {"intrinsics": str(Path(args.out).resolve())})
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


# -------------------------------------------------------------------- arena
def _live_frames(cfg, live: str, n: int, config_path) -> list:
    """``n`` grey frames from ``--live SOURCE``, or (``--live`` alone) from the
    lab file's ``pose_source.device`` (the camera the server tracks with)."""
    from .capture import grab_frames
    if live == "":
        dev = cfg.pose_source.device
        if not dev:
            raise CalibrationError(f"{config_path}: pose_source.device: no camera configured "
                                   "(give --live SOURCE or --images)")
        what = f"{config_path}: pose_source.device {dev!r}"
    else:
        dev, what = live, f"--live {live!r}"
    _hold_devices(camera=dev)
    try:
        return grab_frames(int(dev) if dev.isdigit() else dev, n)
    except ValueError as e:
        raise CalibrationError(f"{what}: {str(e).split(': ', 1)[-1]}") from None


@_releasing_devices
def cmd_arena(args) -> int:
    from .arena import calibrate_floor_images, save_floor
    from .lab_config import check_arena, load_config, update_config
    cfg = load_config(args.config, missing_ok=True)
    if args.init:
        if cfg is not None:
            raise CalibrationError(f"{args.config} exists; --init only writes a new file")
        from .lab_config import example_config, write_config
        write_config(args.config, example_config())
        print(f"wrote an example lab configuration to {args.config}: survey the floor markers, "
              "add the robots (name, port) and edit it")
        return 0
    if cfg is None:
        raise CalibrationError(f"lab configuration {args.config} is missing (create one with --init)")
    problems = check_arena(cfg)
    if problems:
        raise CalibrationError("the arena definition is inconsistent:\n  " + "\n  ".join(problems))
    print(f"arena definition in {args.config}: consistent")
    if args.check_only:
        return 0
    markers = cfg.floor_markers()
    dictionary = cfg.marker_settings.dictionary
    a = {"width_m": cfg.arena.width_m, "height_m": cfg.arena.height_m}
    if args.virtual:
        cam = _virtual_camera((float(a["width_m"]), float(a["height_m"])), markers, args.seed)
        images = [cam.render({}) for _ in range(3)]
        intr = cam.intrinsics if not args.camera else _intrinsics(args.camera)
    else:
        if not args.images and args.live is None:
            raise CalibrationError("give --images FILES, --live (the configured camera) or --virtual")
        cam_file = args.camera or (cfg.checked_file("camera.intrinsics") if cfg.camera and cfg.camera.intrinsics else None)
        if not cam_file:
            raise CalibrationError("no camera intrinsics: give --camera FILE or run `hil calibrate camera` first")
        intr = _intrinsics(cam_file, "--camera" if args.camera else f"{args.config}: camera.intrinsics")
        if args.live is not None:
            images = _live_frames(cfg, args.live, args.frames, args.config)
        else:
            import cv2
            files = _expand(args.images)
            images = [cv2.imread(f, cv2.IMREAD_GRAYSCALE) for f in files]
            unread = [f for f, im in zip(files, images) if im is None]
            if unread:
                raise CalibrationError(f"not an image (cannot be read): {', '.join(unread[:5])}")
    result = calibrate_floor_images(images, markers, intr, dictionary, threshold_mm=args.threshold_mm)
    print(result.report())
    if args.virtual:
        import numpy as np
        g = np.stack(np.meshgrid(np.linspace(-a["width_m"] / 2, a["width_m"] / 2, 9),
                                 np.linspace(-a["height_m"] / 2, a["height_m"] / 2, 9)), -1).reshape(-1, 2)
        est = result.homography.image_to_floor(cam.floor_homography().floor_to_image(g))
        print(f"  vs ground truth over the arena: max {1000 * np.abs(est - g).max():.2f} mm")
    paths = save_floor(result, args.out, plot=not args.no_plot)
    update_config(args.config, "camera", {"floor": str(Path(args.out).resolve())})
    print("wrote " + ", ".join(str(p) for p in paths) + f", updated {args.config}")
    return 0


# ------------------------------------------------------------------- robots
@_releasing_devices
def cmd_robots(args) -> int:
    import sys
    try:
        return _cmd_robots(args)
    except KeyboardInterrupt:
        # Ctrl-C / SIGTERM (hil.cli turns it into KeyboardInterrupt): the
        # routine's and the rig's `finally` sent stop on every link first
        print("hil calibrate robots: interrupted; every robot was sent stop; nothing written",
              file=sys.stderr)
        return 130


def _cmd_robots(args) -> int:
    from .lab_config import load_config, store_robot_results
    from .robots import RoutinePlan, calibrate_robots
    if not args.fallback and not args.config:
        raise CalibrationError("give --config LAB.yaml (the lab's robots, camera and arena) "
                               "or --fallback (the pymunk fallback, no hardware)")
    checks = None                         # the lab file's calibration_checks, else the defaults
    if args.fallback:
        from .rig import FallbackRig
        from .rig import HiddenMiscalibration
        hidden = None
        if args.stuck:
            n = args.robots if args.robots is not None else 5
            names = robot_names(n)
            hidden = HiddenMiscalibration.random(names, args.seed, height_m=0.05)
            for nm in args.stuck.split(","):
                if nm not in hidden.marker_ids:
                    raise CalibrationError(f"--stuck {nm}: no such robot ({names[0]}..{names[-1]})")
                hidden.wheel_factors[names.index(nm)] = 0.0
        rig = FallbackRig(n_robots=args.robots, seed=args.seed, hidden=hidden)
        print(f"fallback rig: {len(rig.robot_names)} robots with hidden miscalibration (seed {args.seed}); "
              f"candidate marker ids {rig.candidate_ids}, mapping unknown to the routine")
    else:
        if not args.config:
            raise CalibrationError("give --config LAB.yaml (the robots, their links and the pose source), "
                                   "or --fallback")
        from .lab_rig import open_config_rig
        cfg = load_config(args.config)
        checks = cfg.calibration_checks
        _hold_devices(cfg, f"{args.config}: ")      # before any link or pose input opens
        rig = open_config_rig(cfg, marker_ids=args.marker_ids or None)
        print(f"{args.config}: calibrating {', '.join(rig.robot_names)} through their links and the "
              f"{cfg.pose_source.kind} pose source, one at a time")
    try:
        result = calibrate_robots(rig, RoutinePlan(), progress=not args.quiet, checks=checks)
    finally:
        rig.close()
    print(result.report())
    print(f"driving: {result.sim_time_s:.1f} s")
    if args.fallback:
        h = rig.hidden
        print("vs hidden truth:")
        for r in result.robots:
            m = h.mounts[r.name]
            f = h.wheel_factors[rig.robot_names.index(r.name)]
            fm = r.fit.mount
            print(f"  {r.name}: id {'ok' if r.marker_id == h.marker_ids[r.name] else 'WRONG'}, "
                  f"heading {math.degrees(fm.heading_offset_rad - m.heading_offset_rad):+.2f} deg, "
                  f"offset {1000 * math.hypot(fm.offset_x_m - m.offset_x_m, fm.offset_y_m - m.offset_y_m):.2f} mm, "
                  f"left {100 * (r.fit.wheels.left_factor / f[0] - 1):+.2f} %, "
                  f"right {100 * (r.fit.wheels.right_factor / f[1] - 1):+.2f} %")
    if not args.config:
        print("no --config: results not written")
        if result.failure():
            raise CalibrationError(result.failure())
        return 0
    section = result.config_section()          # only the robots that passed their checks
    if section:
        store_robot_results(args.config, section)
        print(f"updated the calibration and marker_mount of {', '.join(section)} in {args.config} "
              f"(the previous file is {args.config}.bak)")
    if result.failure():
        raise CalibrationError(result.failure())
    return 0


# ------------------------------------------------------------------ markers
def cmd_markers(args) -> int:
    from hil.lab_config import MarkersModel
    from .lab_config import load_config
    from .sheets import arena_marker_sheets, board_sheet, robot_marker_sheets
    cfg = load_config(args.config) if args.config else None
    mk = cfg.marker_settings if cfg is not None else MarkersModel()
    dictionary = args.dictionary or mk.dictionary
    out = args.out or str(DEFAULT_DIR / f"{args.kind}_markers")
    if args.kind == "robot":
        from .lab_config import robot_marker_ids
        ids = args.ids or (sorted(robot_marker_ids(cfg).values()) if cfg else [])
        if not ids:
            raise CalibrationError("give --ids (e.g. 10-19) or a --config with robot marker ids")
        side = args.side_mm or 1000 * mk.robot_side_m
        paths = robot_marker_sheets(ids, out, side, dictionary, page=args.page, dpi=args.dpi)
    elif args.kind == "arena":
        fms = cfg.floor_markers() if cfg is not None else []
        if args.ids:
            from hil.sources.camera_model import FloorMarker
            fms = [FloorMarker(i, 0.0, 0.0, math.pi / 2, (args.side_mm or 80) / 1000) for i in args.ids]
        if not fms:
            raise CalibrationError("give --config with arena.floor_markers, or --ids and --side-mm")
        paths = arena_marker_sheets(fms, out, dictionary, page=args.page, dpi=args.dpi)
    else:
        paths = board_sheet(_board(args), out, page=args.page, dpi=args.dpi)
    print("wrote " + ", ".join(str(p) for p in paths) + "  (print at 100 % / actual size)")
    return 0


# ------------------------------------------------------------------- parser
def _board_args(p):
    g = p.add_argument_group("ChArUco board")
    g.add_argument("--squares", default="9x6", help="squares across x down (default 9x6)")
    g.add_argument("--square-mm", type=number(1, 1000, lo_open=False), default=30.0)
    g.add_argument("--marker-mm", type=number(1, 1000), default=22.0)
    g.add_argument("--dictionary", default=BOARD_DICTIONARY)
    g.add_argument("--legacy", action="store_true", help="board printed with OpenCV < 4.6")


def add_calibrate_parser(sub) -> None:
    """Add ``calibrate`` with its four subcommands to the ``hil`` parser.  A
    command's CalibrationError is shown as one line with exit status 2 by
    :func:`hil.cli_args.run_command`."""
    c = sub.add_parser("calibrate", help="camera intrinsics, arena floor, robots, printable marker sheets")
    cs = c.add_subparsers(dest="what", required=True)

    p = cs.add_parser("camera", help="intrinsics from ChArUco board images, a live camera or virtual views")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--images", nargs="+", help="image files or glob patterns")
    src.add_argument("--live", metavar="SOURCE", help="camera index or URL for cv2.VideoCapture")
    src.add_argument("--virtual", type=number(1, 200, integer=True), nargs="?", const=18, metavar="N",
                     help="N views rendered by the virtual camera (known ground truth)")
    p.add_argument("--views", type=number(1, 500, integer=True), default=20, help="live: views to capture")
    p.add_argument("--save-views", metavar="DIR", help="live / virtual: save the kept (live) or rendered (virtual) frames here")
    p.add_argument("--min-views", type=number(3, 500, integer=True), default=6)
    p.add_argument("--out", default=str(DEFAULT_DIR / "camera.yaml"), help=".yaml or .json (OpenCV FileStorage)")
    p.add_argument("--config", help="lab configuration YAML to record the file in")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--no-plot", action="store_true")
    _board_args(p)
    p.set_defaults(func=cmd_camera)

    p = cs.add_parser("arena", help="floor homography from the surveyed arena markers; arena definition check")
    p.add_argument("--config", required=True, help="lab configuration YAML (arena section)")
    p.add_argument("--images", nargs="+", help="camera image(s) showing the floor markers")
    p.add_argument("--virtual", action="store_true", help="use a virtual-camera image of the configured arena")
    p.add_argument("--live", nargs="?", const="", metavar="SOURCE",
                   help="frames from a camera (index or URL); alone: the config's pose_source.device")
    p.add_argument("--frames", type=number(1, 100, integer=True), default=3, help="live: frames to use")
    p.add_argument("--camera", help="intrinsics file (default: the config's camera.intrinsics)")
    p.add_argument("--out", default=str(DEFAULT_DIR / "floor.yaml"))
    p.add_argument("--threshold-mm", type=number(0, 1000, lo_open=True), default=5.0,
                   help="warn above this residual")
    p.add_argument("--check-only", action="store_true", help="only check the arena definition")
    p.add_argument("--init", action="store_true", help="write an example lab configuration to --config")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--no-plot", action="store_true")
    p.set_defaults(func=cmd_arena)

    p = cs.add_parser("robots", help="marker id, marker offset / heading offset, wheel factors and axle per robot")
    p.add_argument("--config", help="lab configuration YAML: its robots are driven through their links and "
                                    "watched by its pose source; their calibration is written back")
    p.add_argument("--fallback", action="store_true",
                   help="against the pymunk fallback with hidden miscalibration (no hardware)")
    p.add_argument("--robots", type=number(1, MAX_ROBOTS, integer=True), default=None,
                   help=f"fallback: number of robots, 1 .. {MAX_ROBOTS} (default 5)")
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--stuck", metavar="NAMES", help="fallback: these robots' wheels do not turn (see the error)")
    p.add_argument("--marker-ids", type=id_list, help="camera: robot marker ids in use, e.g. 10-14 (default markers.robot_ids)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_robots)

    p = cs.add_parser("markers", help="printable PDF / PNG sheets at exact size")
    p.add_argument("kind", choices=["robot", "arena", "board"])
    p.add_argument("--ids", type=id_list, help="marker ids, e.g. 10-19 or 0,1,2,3")
    p.add_argument("--side-mm", type=number(1, 1000), default=None, help="marker side (robot default 45, arena 80)")
    p.add_argument("--config", help="take ids / sizes / floor markers from the lab configuration")
    p.add_argument("--out", help="output stem (writes STEM.pdf and STEM_p1.png ...)")
    p.add_argument("--page", default="A4")
    p.add_argument("--dpi", type=number(72, 1200, integer=True), default=300)
    _board_args(p)
    p.set_defaults(func=cmd_markers, dictionary=None)
