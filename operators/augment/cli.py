"""``sonoflow augment``: apply an augmentation to your own image and bone mask, or draw a grid of them,
to see what a transform does before training with it. Heavy imports stay inside the command."""

from __future__ import annotations

import argparse
from typing import Any

HELP_PARAM = ("override a parameter: NAME=VALUE fixes a range at VALUE, NAME=LO,HI sets it; "
              "TRANSFORM.NAME=... targets one transform when several are given (repeatable)")


def parse_params(items: list[str], names: list[str]) -> dict[str, dict[str, Any]]:
    """``["d_probe_px=60", "snr.i_b=1,1.4"]`` -> per-transform overrides; a bare NAME goes to every
    transform that has it, and to none is an error."""
    from operators.augment import AugmentError, parameters

    out: dict[str, dict[str, Any]] = {n: {} for n in names}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not raw:
            raise AugmentError(f"--param {item!r}: expected NAME=VALUE or NAME=LO,HI")
        values = [v.strip() for v in raw.split(",")]
        value: Any = values[0] if len(values) == 1 else values
        target, _, param = key.rpartition(".")
        if target and target not in names:
            raise AugmentError(f"--param {item!r}: {target!r} is not one of the transforms given ({', '.join(names)})")
        hits = [n for n in ([target] if target else names) if param in parameters(n)]
        if not hits:
            known = "; ".join(f"{n}: {', '.join(parameters(n))}" for n in names)
            raise AugmentError(f"--param {item!r}: no transform given has a parameter {param!r} ({known})")
        for n in hits:
            out[n][param] = value
    return out


def describe(params: Any) -> str:
    """A short caption of a draw: its numbers, 3 significant digits."""
    import dataclasses

    parts = []
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if f.name in ("d_probe_px", "r_i", "i_b", "i_bg", "angle_deg", "dx_frac", "dy_frac", "scale",
                      "shear_x_deg", "shear_y_deg", "factor"):
            parts.append(f"{f.name}={value:.3g}")
    return " ".join(parts)


def cmd_augment(args: argparse.Namespace) -> int:
    from pathlib import Path

    import cv2
    import numpy as np

    from operators.augment import REGISTRY, AugmentError, Compose, NoBoneError, make_transform, parameters
    from operators.augment.deformation import DeformationParams, effective_d_probe_px
    from operators.augment.figure import grid_figure

    if args.list:
        for name in sorted(REGISTRY):
            cls = REGISTRY[name]
            kind = "physics, needs a bone mask" if cls.needs_bone else "classical"
            defaults = ", ".join(f"{k}={v}" for k, v in parameters(name).items())
            print(f"{name:14s} ({kind}): {defaults}")
        return 0
    if args.image is None or not args.transform or args.out is None:
        print("error: give IMAGE, --transform NAME and --out OUT.png (or --list)")
        return 2
    image = cv2.imread(args.image, cv2.IMREAD_GRAYSCALE)
    if image is None:
        print(f"error: {args.image}: not an image OpenCV can read")
        return 2
    mask = None
    if args.mask is not None:
        mask = cv2.imread(args.mask, cv2.IMREAD_GRAYSCALE)
        if mask is None:
            print(f"error: {args.mask}: not an image OpenCV can read")
            return 2
        if mask.shape != image.shape:
            print(f"error: {args.mask}: mask is {mask.shape[1]}x{mask.shape[0]}, "
                  f"image {args.image} is {image.shape[1]}x{image.shape[0]}")
            return 2
    if args.crop_rows:
        image = image[: args.crop_rows]
        mask = None if mask is None else mask[: args.crop_rows]
    try:
        overrides = parse_params(args.param, args.transform)
        transforms = tuple(make_transform(n, **{**overrides[n], "p": 1.0}) for n in args.transform)
    except AugmentError as exc:
        print(f"error: {exc}")
        return 2
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.grid:
        try:
            figure, notes = grid_figure(image, mask, transforms, args.grid, rng, on_no_bone=args.no_bone,
                                        height_px=args.tile_px)
        except NoBoneError as exc:
            print(f"error: {args.mask or args.image}: {exc} (--no-bone skip shows the image unchanged)")
            return 1
        for note in notes:
            print(note)
        if not cv2.imwrite(str(out), figure, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
            print(f"error: could not write {out}")
            return 2
        print(f"wrote {out} ({len(transforms)} transform(s) x {args.grid} draws, seed {args.seed})")
        return 0
    compose = Compose(transforms, args.no_bone)
    draws = compose.draw(rng)
    try:
        result = compose.apply(image, mask, draws)
    except NoBoneError as exc:
        print(f"error: {args.mask or args.image}: {exc} (--no-bone skip writes the image unchanged)")
        return 1
    for name, reason in result.skipped:
        print(f"skipped {name}: {reason}")
    if not cv2.imwrite(str(out), result.image):
        print(f"error: could not write {out}")
        return 2
    if args.out_mask is not None:
        if result.mask is None:
            print("error: --out-mask needs --mask")
            return 2
        Path(args.out_mask).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(args.out_mask), result.mask)
    for d in draws:
        note = "" if d.name in result.applied else " (skipped)"
        if isinstance(d.params, DeformationParams) and mask is not None and (mask > 0).any() and not note:
            applied = effective_d_probe_px(mask > 0, d.params.d_probe_px, d.params.max_strain)
            note = f" ({applied:.3g} applied: at most max_strain of the shallowest bone depth)" if (
                applied < d.params.d_probe_px) else ""
        print(f"{d.name}: {describe(d.params) or '(no parameters)'}{note}")
    print(f"wrote {out}" + (f" and {args.out_mask}" if args.out_mask else ""))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """``sonoflow evaluate augmentation``: the Table 7.2 experiment (operators/augment/experiment.py)."""
    import dataclasses
    from pathlib import Path

    from operators.augment.datasets import DatasetError
    from operators.augment.experiment import PROFILES, run_experiment

    cfg = PROFILES[args.profile]
    given = (("rows", tuple(args.row) if args.row else None), ("folds", args.folds), ("run_folds", args.run_folds),
             ("subjects", args.subjects), ("frames", args.frames), ("seg_epochs", args.seg_epochs),
             ("cls_epochs", args.cls_epochs), ("pymust_images", args.pymust), ("seed", args.seed), ("lr", args.lr))
    overrides: dict[str, Any] = {k: v for k, v in given if v is not None}
    if args.size:
        try:
            rows_px, cols_px = (int(v) for v in args.size.lower().split("x"))
        except ValueError:
            print(f"error: --size {args.size!r}: expected ROWSxCOLS, e.g. 96x48")
            return 2
        overrides.update(rows_px=rows_px, cols_px=cols_px)
    cfg = dataclasses.replace(cfg, **overrides)
    try:
        cfg.validate()
        res = run_experiment(cfg, Path(args.out), cache=None if args.no_cache else Path(args.cache))
    except (ValueError, DatasetError) as exc:
        print(f"error: {exc}")
        return 2
    print((Path(args.out) / "results.md").read_text())
    print(f"wrote {args.out}/results.md, results.csv, summary.csv, augmentations.png "
          f"({res.timings['wall_s']:.0f} s wall, {res.timings['cpu_s']:.0f} s CPU)")
    return 0


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    """Add ``sonoflow augment`` and ``sonoflow evaluate augmentation``."""
    e = groups["evaluate"].add_parser(
        "augmentation", help="seed Table 7.2: U-Net / DenseNet121 trained with each augmentation, 5-fold by subject",
        description="Rows none, classical, reverberation, deformation, snr, all, usaugment, trivialaugment; test "
                    "sets: held-out rig subjects, a shifted rig set, PyMUST phantoms. Writes results.md, "
                    "results.csv, summary.csv and augmentations.png into --out. Data cached under --cache.")
    e.add_argument("--profile", choices=["quick", "medium", "full"], default="quick",
                   help="quick: CI, 2-3 min; medium: about 40 min on 2 shared cores; full: days on 2 cores")
    e.add_argument("--out", required=True, help="output directory")
    e.add_argument("--row", action="append", metavar="ROW", help="run only these rows (repeatable)")
    e.add_argument("--folds", type=int, help="subject folds in the split")
    e.add_argument("--run-folds", type=int, help="how many of the folds to run")
    e.add_argument("--subjects", type=int, help="rig subjects in the 5-fold pool")
    e.add_argument("--frames", type=int, help="frames per subject")
    e.add_argument("--size", help="training size ROWSxCOLS (both divisible by 8)")
    e.add_argument("--seg-epochs", type=int, help="U-Net epochs")
    e.add_argument("--cls-epochs", type=int, help="DenseNet121 epochs")
    e.add_argument("--pymust", type=int, help="PyMUST phantoms in the test set (0: none)")
    e.add_argument("--lr", type=float, help="Adam learning rate (seed: 0.01)")
    e.add_argument("--seed", type=int, help="seed of folds, initial weights and augmentation draws")
    e.add_argument("--cache", default="datasets/augment", help="cache directory (default datasets/augment)")
    e.add_argument("--no-cache", action="store_true", help="render everything, write no cache")
    e.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("augment", help="apply a (physics-inspired) ultrasound augmentation to an image and mask",
                       description="Seed ch. 7: deformation, reverberation and snr need a bone mask (> 0 = bone); "
                                   "rotation, translation, scaling, shearing, brightness, hflip, vflip do not. "
                                   "vflip is physically wrong (ch. 7.1.2) and shown for comparison only.")
    p.add_argument("image", nargs="?", help="a grey B-mode image (rows = depth from the transducer)")
    p.add_argument("--mask", help="its bone mask (same size; > 0 is bone)")
    p.add_argument("--transform", action="append", default=[], metavar="NAME",
                   help="transform to apply (repeat to chain them in order); --list shows them")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE", help=HELP_PARAM)
    p.add_argument("--seed", type=int, default=0, help="seed of the draw (same seed, same output)")
    p.add_argument("--out", help="OUT.png: the augmented image, or the grid with --grid")
    p.add_argument("--out-mask", help="OUT_MASK.png: the mask warped with the image")
    p.add_argument("--grid", type=int, nargs="?", const=6, default=0, metavar="N",
                   help="write a grid: the original and N draws (default 6) per transform, mask outlined")
    p.add_argument("--tile-px", type=int, default=256, metavar="H", help="grid tile height in pixels (default 256)")
    p.add_argument("--no-bone", choices=["error", "skip"], default="error",
                   help="a physics transform on an image without bone label: refuse (default) or skip")
    p.add_argument("--crop-rows", type=int, default=0, metavar="N",
                   help="keep only the first N rows (the shallow part of a deep frame) of image and mask")
    p.add_argument("--list", action="store_true", help="list the transforms and their default parameters")
    p.set_defaults(func=cmd_augment)
