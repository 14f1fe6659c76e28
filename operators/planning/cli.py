"""``sonoflow evaluate shadow``: the seed's ch. 8 experiment (Tables 8.2-8.3) on the rig's phantoms."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_shadow(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from operators.planning.evaluate import FULL, QUICK, run

    profile = QUICK if args.quick else FULL
    if args.phantom:
        profile = replace(profile, phantoms=tuple(args.phantom))
    if args.medium:
        profile = replace(profile, media=tuple(args.medium))
    if args.random_seeds is not None:
        profile = replace(profile, random_seeds=args.random_seeds)
    out = Path(args.out)
    _, text = run(profile, out, seed=args.seed)
    print(text)
    print(f"wrote {out / 'shadow.md'}, {out / 'shadow.csv'}, {out / 'shadow.png'}")
    return 0


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    """Add ``sonoflow evaluate shadow``."""
    names = ["square", "two_plates", "parallel_beams", "non_parallel_beams"]
    p = groups["evaluate"].add_parser(
        "shadow", help="shadow-aware scan planning on the ch. 8 phantoms (seed Tables 8.2-8.3)",
        description="Perpendicular sweep (baseline), random poses and volume coverage plans, each with and "
                    "without the shadow reduction pass, rendered at kinematic poses; Markdown, CSV and PNG.")
    p.add_argument("--quick", action="store_true", help="one phantom, soft tissue, coarse frames (under a minute)")
    p.add_argument("--phantom", action="append", choices=names, help="only this phantom (repeatable)")
    p.add_argument("--medium", action="append", choices=["soft_tissue", "water"], help="only this medium")
    p.add_argument("--random-seeds", type=int, help="random scans averaged (default: 10 full, 2 quick)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random scans")
    p.add_argument("--out", default="out/shadow", help="output folder (default out/shadow)")
    p.set_defaults(func=cmd_shadow)
