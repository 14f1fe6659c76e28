"""``sonoflow dataset facets``, ``sonoflow train facets`` and ``sonoflow evaluate facets``.

Imports stay inside the command functions: every ``sonoflow`` start imports this module.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def cmd_dataset_facets(args: argparse.Namespace) -> int:
    import time

    from operators.facets.dataset import PROFILES, FacetDatasetError, generate_dataset

    start = time.perf_counter()
    try:
        settings = PROFILES["quick" if args.quick else args.profile]()
        result = generate_dataset(Path(args.out), args.subjects, args.seed, settings, jobs=args.jobs,
                                  progress=lambda line: print(line, flush=True))
    except FacetDatasetError as exc:
        print(f"error: {exc}")
        return 2
    subjects = result["manifest"]["subjects"]
    print(f"wrote {len(subjects)} subjects, {sum(s['frames'] for s in subjects)} frames "
          f"({sum(s['facet_frames'] for s in subjects)} facet) to {args.out} in {time.perf_counter() - start:.0f} s")
    return 0


def cmd_train_facets(args: argparse.Namespace) -> int:
    if args.task == "heatmap":
        return cmd_train_facets_heatmap(args)
    from dataclasses import replace

    from operators.facets.dataset import FacetDatasetError
    from operators.facets.train import FacetTrainConfig, quick_config, train_and_save

    try:
        cfg = quick_config(args.seed) if args.quick else FacetTrainConfig(seed=args.seed)
        overrides = {k: v for k, v in (("arch", args.arch), ("epochs", args.epochs), ("threads", args.threads),
                                       ("store", args.store)) if v is not None}
        cfg = replace(cfg, **overrides)
        meta = train_and_save(Path(args.data), Path(args.out), cfg, progress=lambda line: print(line, flush=True))
    except FacetDatasetError as exc:
        print(f"error: {exc}")
        return 2
    m = meta["metrics"]
    print(f"wrote {args.out} ({meta['bytes'] / 1e6:.1f} MB) and its JSON; best epoch {meta['best_epoch']}: "
          f"validation accuracy {m['val_accuracy']:.3f} (majority class {m['val_majority']:.3f}); "
          f"{meta['wall_s']:.0f} s")
    return 0


def cmd_train_facets_heatmap(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from operators.facets.dataset import FacetDatasetError
    from operators.facets.heatmap import HeatmapTrainConfig, quick_heatmap_config, train_heatmap_and_save

    try:
        cfg = quick_heatmap_config(args.seed) if args.quick else HeatmapTrainConfig(seed=args.seed)
        overrides = {k: v for k, v in (("epochs", args.epochs), ("threads", args.threads), ("width", args.width),
                                       ("stride", args.stride), ("arch", args.arch)) if v is not None}
        cfg = replace(cfg, **overrides)
        meta = train_heatmap_and_save(Path(args.data), Path(args.out), cfg,
                                      progress=lambda line: print(line, flush=True))
    except FacetDatasetError as exc:
        print(f"error: {exc}")
        return 2
    m = meta["metrics"]
    print(f"wrote {args.out} ({meta['bytes'] / 1e6:.2f} MB) and its JSON; best epoch {meta['best_epoch']}: "
          f"validation in-plane error {m['val_mean_mm']:.2f} mm (median {m['val_median_mm']:.2f}, within 5 mm "
          f"{m['val_within_5mm']:.2f}); {meta['wall_s']:.0f} s")
    return 0


def cmd_evaluate_facets(args: argparse.Namespace) -> int:
    from operators.facets.dataset import FacetDatasetError
    from operators.facets.evaluate import evaluate, markdown, write_csv, write_localisation_csv
    from operators.facets.heatmap import HeatmapModelError
    from operators.facets.train import FacetModelError

    try:
        report = evaluate(Path(args.data), Path(args.weights), split=args.split, threads=args.threads,
                          heatmap_weights=Path(args.heatmap_weights) if args.heatmap_weights else None)
    except (FacetDatasetError, FacetModelError, HeatmapModelError, ValueError) as exc:
        print(f"error: {exc}")
        return 2
    text = markdown(report, command="sonoflow " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["evaluate"] else "")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "facets.md").write_text(text)
    write_csv(out / "facets.csv", report["results"])
    if report.get("localisation"):
        write_localisation_csv(out / "facets_localisation.csv", report["localisation"])
    print(text)
    print(f"wrote {out / 'facets.md'} and {out / 'facets.csv'}")
    return 0


def cmd_evaluate_facets_bone(args: argparse.Namespace) -> int:
    import numpy as np

    from operators.facets.bone import bone_probability, mask_scores
    from operators.facets.dataset import FacetDatasetError, load_manifest, load_subject, split_entries

    try:
        manifest = load_manifest(args.data)
        row_spacing_m = float(manifest["settings"]["depth_m"]) / int(manifest["settings"]["size"])
        frames, masks = [], []
        for entry in split_entries(args.data, args.split):
            for sweep in load_subject(Path(args.data) / entry["file"]).sweeps.values():
                frames.append(sweep.frames[::args.every])
                masks.append(sweep.bone_mask[::args.every])
    except FacetDatasetError as exc:
        print(f"error: {exc}")
        return 2
    f, m = np.concatenate(frames), np.concatenate(masks)
    p = np.stack([bone_probability(x, row_spacing_m) for x in f])
    print(f"{len(f)} frames of the {args.split} split (every {args.every}th), bone pixels {m.mean():.4f}; "
          f"precision / recall with {args.tolerance} px slack")
    print("| map | ROC AUC | threshold | precision | recall |")
    print("|---|---|---|---|---|")
    bright = f.astype(np.float64) / 255.0
    for name, values in (("bone probability", p), ("brightness (baseline)", bright)):
        for t in args.thresholds if name == "bone probability" else [float(np.quantile(bright, 1 - (p >= 0.1).mean()))]:
            s = mask_scores(values, m, threshold=t, tolerance_px=args.tolerance)
            print(f"| {name} | {s['auc']:.3f} | {t:.3f} | {s['precision']:.3f} | {s['recall']:.3f} |")
    return 0


def cmd_evaluate_facets_bone_real(args: argparse.Namespace) -> int:
    from operators.facets.real import figure, real_bone_maps, report_rows

    try:
        maps = real_bone_maps(args.data, frames=tuple(args.frames))
    except (FileNotFoundError, IndexError, ValueError) as exc:
        print(f"error: {exc}")
        return 2
    print("| sequence | frame | method | top pixels | shadow ratio | echo ratio | median depth (mm) | largest part "
          "share | its width (mm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in report_rows(maps):
        print(f"| {r['sequence']} | {r['frame']} | {r['method']} | {r['pixels']:.0f} | {r['shadow_ratio']:.2f} | "
              f"{r['echo_ratio']:.2f} | {r['top_depth_mm']:.1f} | {r['largest_share']:.2f} | "
              f"{r['largest_width_mm']:.1f} |")
    print(f"wrote {figure(maps, args.out)}")
    return 0


def register(sub: argparse._SubParsersAction, groups: dict[str, argparse._SubParsersAction]) -> None:
    del sub
    d = groups["dataset"].add_parser(
        "facets", help="simulated Dataset III: paramedian-sagittal sweeps over the facet joints, frames labelled")
    d.add_argument("--subjects", type=int, default=19, help="subjects (seed: 19), split train/val/test as 12/3/4")
    d.add_argument("--seed", type=int, default=0, help="dataset seed: subjects SEED*1000 + k (default 0)")
    d.add_argument("--out", default="datasets/facets", help="dataset directory (default datasets/facets)")
    d.add_argument("--quick", action="store_true", help="same as --profile quick")
    d.add_argument("--profile", choices=["quick", "medium", "full"], default="full",
                   help="full: 5 joints x 2 sides, 50 mm sweeps at 13 Hz, 128 scanlines x 256 samples; medium: "
                        "the same joints and sweeps at 6.5 Hz with 64 x 128; quick: L4-L5 and L3-L4, 40 mm, 6.5 Hz, "
                        "64 x 128")
    d.add_argument("--jobs", type=int, default=1, help="worker processes, one subject each (default 1)")
    d.set_defaults(func=cmd_dataset_facets)

    t = groups["train"].add_parser("facets", help="train the facet frame classifier or (--task heatmap) the joint "
                                                   "localiser (seed ch. 6.2.8)")
    t.add_argument("--task", choices=["frame", "heatmap"], default="frame",
                   help="frame: the facet / no facet classifier (default); heatmap: the U-Net that finds the joint "
                        "in a facet frame (image, bone probability, depth gradient in)")
    t.add_argument("--data", required=True, help="directory from `sonoflow dataset facets`")
    t.add_argument("--out", required=True, help="WEIGHTS.pt (metadata beside it as WEIGHTS.json)")
    t.add_argument("--quick", action="store_true",
                   help="frame: the small CNN for 6 epochs at lr 0.002 (about a minute on one core); heatmap: width 8, "
                        "12 epochs at lr 0.003")
    t.add_argument("--arch", choices=["resnet18", "small", "unet-small", "fcn_resnet50", "fcn_resnet101"], default=None,
                   help="frame: resnet18 (default) or small (quick's); heatmap: unet-small (default) or torchvision's "
                        "fcn_resnet50 / fcn_resnet101 (the seed's, from scratch)")
    t.add_argument("--epochs", type=int, default=None, help="default 30 (quick: 6); heatmap 12")
    t.add_argument("--store", choices=["float32", "float16", "int8"], default=None,
                   help="frame: how the weights file keeps floats (default float32; int8: ResNet18 in 11 MB)")
    t.add_argument("--width", type=int, default=None, help="heatmap: U-Net channels at full resolution (default 16)")
    t.add_argument("--stride", type=int, default=None,
                   help="heatmap: train on every STRIDE-th facet frame (default 1)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads (default 1)")
    t.set_defaults(func=cmd_train_facets)

    e = groups["evaluate"].add_parser("facets", help="facet plane identification on held-out subjects (seed 6.3.3)")
    e.add_argument("--data", required=True, help="directory from `sonoflow dataset facets`")
    e.add_argument("--weights", required=True, help="WEIGHTS.pt from `sonoflow train facets`")
    e.add_argument("--heatmap-weights", default=None,
                   help="WEIGHTS.pt from `sonoflow train facets --task heatmap`: adds the joint localisation rows")
    e.add_argument("--split", default="test", choices=["test", "val", "train", "all"],
                   help="the subjects to score (default test; all: a cohort of another seed, held out whole)")
    e.add_argument("--out", default="results/facets", help="directory for facets.md and facets.csv")
    e.add_argument("--threads", type=int, default=1)
    e.set_defaults(func=cmd_evaluate_facets)

    b = groups["evaluate"].add_parser(
        "facets-bone", help="the bone probability map against a facet dataset's bone masks, beside brightness")
    b.add_argument("--data", required=True, help="directory from `sonoflow dataset facets`")
    b.add_argument("--split", default="test", choices=["test", "val", "train"])
    b.add_argument("--every", type=int, default=6, help="every N-th frame of each sweep (default 6)")
    b.add_argument("--tolerance", type=int, default=1, help="pixels of slack for precision / recall (default 1)")
    b.add_argument("--thresholds", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    b.set_defaults(func=cmd_evaluate_facets_bone)

    r = groups["evaluate"].add_parser(
        "facets-bone-real", help="the bone probability map on the real in-vivo frames of shared/data/real_us (figure)")
    r.add_argument("--data", default=None, help="folder of the PLUS sequences (default ../shared/data/real_us)")
    r.add_argument("--frames", type=int, nargs="+", default=[0], help="frame numbers of each sequence (default 0)")
    r.add_argument("--out", default="docs/figures/facets_real_bone_probability.png", help="PNG to write")
    r.set_defaults(func=cmd_evaluate_facets_bone_real)
