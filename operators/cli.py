"""The operators' subcommands of ``sonoflow`` (entry point ``sonoflow.commands``):
``confidence`` (a confidence map of an image) and ``compound`` (a PLUS sequence into a volume), and
the groups ``dataset``, ``train`` and ``evaluate``, whose verbs each operator package adds from its
own ``cli.py`` (``register(sub, groups)``), so one package's commands never touch another's file."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import pkgutil
from pathlib import Path

GROUPS = {
    "dataset": "generate a seeded, reproducible dataset",
    "train": "train a model on the CPU and write its weights with their metadata",
    "evaluate": "run an evaluation of the seed's protocols and print its tables",
}


def cmd_confidence(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from operators.confidence import ConfidenceInputError, confidence_map
    from operators.confidence.pardiso import SolverUnavailable

    image = cv2.imread(args.image, cv2.IMREAD_GRAYSCALE)
    if image is None:
        print(f"error: {args.image}: not an image OpenCV can read")
        return 2
    try:
        conf = confidence_map(image, args.alpha, args.beta, args.gamma, args.sink,
                              method=args.solver, threads=args.threads)
    except (ConfidenceInputError, SolverUnavailable) as exc:
        print(f"error: {args.image}: {exc}")
        return 1
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".npy":
        np.save(out, conf)
    else:
        cv2.imwrite(str(out), np.round(conf * 255).astype(np.uint8))
    print(f"wrote {out} ({conf.shape[0]}x{conf.shape[1]}, confidence {conf.min():.3f}..{conf.max():.3f})")
    return 0


def cmd_compound(args: argparse.Namespace) -> int:
    from operators.compounding.plus import compound_sequence

    report = compound_sequence(Path(args.sequence), Path(args.config), Path(args.out),
                               spacing_mm=args.spacing_mm, method=args.method)
    print(report)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``sonoflow confidence`` and ``sonoflow compound``."""
    p = sub.add_parser("confidence", help="confidence map of an ultrasound image (Karamalis et al. 2012)")
    p.add_argument("image", help="a grey image (png, jpg, ...); rows are depth")
    p.add_argument("--alpha", type=float, default=2.0, help="depth attenuation (default 2)")
    p.add_argument("--beta", type=float, default=90.0, help="edge contrast (default 90)")
    p.add_argument("--gamma", type=float, default=0.05, help="horizontal/diagonal penalty (default 0.05)")
    p.add_argument("--sink", choices=["all", "mid", "min"], default="all", help="sinks on the last row")
    p.add_argument("--solver", choices=["cholmod", "pardiso"], default="cholmod",
                   help="cholmod (default) or pardiso (MKL: pip install -e '.[pardiso]')")
    p.add_argument("--threads", type=int, default=1, help="pardiso's threads (default 1)")
    p.add_argument("--out", required=True, help="MAP.npy (float32) or MAP.png (0-255)")
    p.set_defaults(func=cmd_confidence)
    c = sub.add_parser("compound", help="reconstruct a volume from a PLUS tracked sequence")
    c.add_argument("sequence", help="SEQ.igs.mha")
    c.add_argument("--config", required=True, help="PLUS device-set config (ImageToProbe, VolumeReconstruction)")
    c.add_argument("--out", required=True, help="VOL.nrrd")
    c.add_argument("--spacing-mm", type=float, help="override the config's output spacing")
    c.add_argument("--method", choices=["pixel", "voxel"], help="override the config's interpolation")
    c.set_defaults(func=cmd_compound)

    groups: dict[str, argparse._SubParsersAction] = {}
    for name, text in GROUPS.items():
        group = sub.add_parser(name, help=text)
        groups[name] = group.add_subparsers(dest=f"{name}_what", required=True, metavar="WHAT")
    import operators

    for info in sorted(pkgutil.iter_modules(operators.__path__), key=lambda m: m.name):
        if info.ispkg and importlib.util.find_spec(f"operators.{info.name}.cli") is not None:
            importlib.import_module(f"operators.{info.name}.cli").register(sub, groups)
