"""The rig's subcommands of ``sonoflow`` (found through the ``sonoflow.commands`` entry point, so
the runtime's CLI knows nothing of the rig)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_simulate_frame(args: argparse.Namespace) -> int:
    from simrig.render_cli import render_to_png

    orientation = "paramedian_sagittal" if args.orientation == "sagittal" else args.orientation
    render_to_png(args.seed, args.position_mm, orientation, args.force_n, Path(args.out),
                  Path(args.mask_out) if args.mask_out else None)
    print(f"wrote {args.out}" + (f" and {args.mask_out}" if args.mask_out else ""))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``sonoflow simulate ...``."""
    p = sub.add_parser("simulate", help="simulated rig utilities")
    simsub = p.add_subparsers(dest="what", required=True)
    f = simsub.add_parser("frame", help="render one emulated ultrasound frame")
    f.add_argument("--seed", type=int, required=True)
    f.add_argument("--position-mm", type=float, required=True)
    f.add_argument("--orientation", choices=["transverse", "sagittal"], default="transverse")
    f.add_argument("--force-n", type=float, default=10.0)
    f.add_argument("--out", required=True)
    f.add_argument("--mask-out")
    f.set_defaults(func=cmd_simulate_frame)
