"""``sonoflow dataset spine`` and ``sonoflow train classifier``: the image side of level counting.

Imports stay inside the command functions: every ``sonoflow`` start imports this module.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def cmd_dataset_spine(args: argparse.Namespace) -> int:
    import time

    import numpy as np

    from operators.levels.dataset import DatasetError, full_plan, generate_cohort, quick_plan

    try:
        if args.quick:
            plan = quick_plan(size=args.size)
        else:
            plan = full_plan(args.train, args.test, train_sweeps=args.train_sweeps, test_sweeps=args.test_sweeps,
                             size=args.size)
    except DatasetError as exc:
        print(f"error: {exc}")
        return 2
    out = Path(args.out)
    train_sets = ",".join(sorted({s.dataset for s in plan.train_sweeps}))
    test_sets = ",".join(sorted({s.dataset for s in plan.test_sweeps}))
    print(f"cohort -> {out}: {len(plan.train_seeds)} training subjects ({train_sets} sweeps), "
          f"{len(plan.test_seeds)} test subjects ({test_sets}); "
          f"frames {plan.settings.size}x{plan.settings.size} at {plan.settings.frame_hz:g} Hz; {args.jobs} processes",
          flush=True)
    start = time.perf_counter()
    result = generate_cohort(out, plan, jobs=args.jobs, resume=args.resume,
                             progress=lambda line: print(line, flush=True))
    wall = np.asarray(result["wall_s"])
    subjects = result["manifest"]["subjects"]
    frames = sum(s["frames"] for s in subjects)
    print(f"wrote {len(subjects)} subjects, {frames} frames in {time.perf_counter() - start:.0f} s "
          f"(per subject {wall.mean():.0f} s mean, {wall.min():.0f}-{wall.max():.0f} s, in {args.jobs} processes); "
          f"manifest {out / 'manifest.json'}")
    return 0


def cmd_train_classifier(args: argparse.Namespace) -> int:
    from operators.levels.dataset import DatasetError
    from operators.levels.train import TrainConfig, cross_validate, score_weights, train_and_save

    cfg = TrainConfig(arch=args.arch, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                      threads=args.threads, sweeps=tuple(args.sweeps.split(",")) if args.sweeps else None,
                      init_weights=str(args.init_weights) if args.init_weights else None,
                      max_frames=args.max_frames, store=args.store)
    try:
        if args.score:
            print(score_weights(Path(args.data), Path(args.score), sweeps=cfg.sweeps))
            return 0
        if args.folds:
            out = Path(args.out) if args.out else None
            report: Any = cross_validate(Path(args.data), cfg, folds=args.folds, out=out,
                                         progress=lambda line: print(line, flush=True))
        else:
            if not args.out:
                print("error: --out WEIGHTS.pt is required (unless --folds)")
                return 2
            report = train_and_save(Path(args.data), Path(args.out), cfg, progress=lambda line: print(line, flush=True))
    except DatasetError as exc:
        print(f"error: {exc}")
        return 2
    print(report)
    return 0


def cmd_train_tcn(args: argparse.Namespace) -> int:
    from operators.levels.train_tcn import run_training

    return run_training(args)


def cmd_evaluate_spine(args: argparse.Namespace) -> int:
    from operators.levels.evaluate import run_evaluation

    return run_evaluation(args)


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    from operators.levels.eval_args import add_evaluate_arguments, add_train_tcn_arguments  # argparse only

    del sub
    d = groups["dataset"].add_parser(
        "spine", help="simulated cohort like the seed's Datasets I-II (frames, labels, wrench, ground truth)")
    d.add_argument("--out", default="datasets/spine", help="cohort directory (default datasets/spine)")
    d.add_argument("--quick", action="store_true", help="4 training + 2 test subjects, 80 mm Dataset I sweeps")
    d.add_argument("--train", type=int, default=30, help="training subjects, seeds 1000.. (default 30)")
    d.add_argument("--test", type=int, default=20, help="test subjects, seeds 2000.. (default 20)")
    d.add_argument("--train-sweeps", default="I,II",
                   help="sweep sets of training subjects: I (2 N, 20 mm/s), II (2/10/15 N x 12/20/40 mm/s), "
                        "protocol (10 N below BMI 23 else 15 N, 20 mm/s); default I,II")
    d.add_argument("--test-sweeps", default="I,protocol", help="sweep sets of test subjects (default I,protocol)")
    d.add_argument("--size", type=int, default=128, help="frames stored resized to SIZE x SIZE (default 128)")
    d.add_argument("--jobs", type=int, default=2, help="worker processes, one subject each (default 2)")
    d.add_argument("--resume", action="store_true",
                   help="keep subject files already in --out that read back (the same command writes the same bytes)")
    d.set_defaults(func=cmd_dataset_spine)

    t = groups["train"].add_parser("classifier", help="train the vertebra classifier (ResNet18/DenseNet121/VGG11-BN)")
    t.add_argument("--data", required=True, help="cohort directory from `sonoflow dataset spine`")
    t.add_argument("--arch", default="resnet18", choices=["resnet18", "densenet121", "vgg11_bn"])
    t.add_argument("--epochs", type=int, default=8)
    t.add_argument("--batch-size", type=int, default=32)
    t.add_argument("--lr", type=float, default=5e-4, help="Adam learning rate (seed: 0.0005)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    t.add_argument("--sweeps", default=None, help="train on sweeps whose names start with these (comma list, "
                                                  "e.g. I_); default all")
    t.add_argument("--max-frames", type=int, default=None, help="subsample the training frames to at most this many")
    t.add_argument("--init-weights", type=Path, default=None, help="a local ImageNet state_dict to start from")
    t.add_argument("--store", default="float32", choices=["float32", "float16", "int8"],
                   help="weights file storage: float16 halves it, int8 (per output channel, dequantised at load) "
                        "quarters it (ResNet18: 45 / 22 / 11 MB)")
    t.add_argument("--folds", type=int, default=0, help="K-fold cross-validation by subject instead of one model")
    t.add_argument("--score", default=None, metavar="WEIGHTS.pt",
                   help="no training: score these weights on --data's test split and write it into their JSON")
    t.add_argument("--out", default=None, help="WEIGHTS.pt (metadata beside it as WEIGHTS.json); with --folds a "
                                               "JSON report")
    t.set_defaults(func=cmd_train_classifier)

    tcn = groups["train"].add_parser("tcn", help="train the multi-stage TCN on image, force and fusion signals")
    add_train_tcn_arguments(tcn)
    tcn.set_defaults(func=cmd_train_tcn)
    e = groups["evaluate"].add_parser("spine", help="level counting on held-out subjects (seed Tables 6.2-6.4)")
    add_evaluate_arguments(e)
    e.set_defaults(func=cmd_evaluate_spine)
