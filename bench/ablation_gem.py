"""The paper's Table I (GEM ablation) on the homography sequences, every model measured in this one run.

    python bench/ablation_gem.py --wo-gem runs/glfeat-wo-gem-alike/export.pth [--with-gem glfeat/weights/glfeat.pth]
        [--preset glfeat-ms5-n5000] [--root DIR | --data DIR] [--shared-weights DIR]

Rows: GLFeat with GEM (default: the shipped weights), GLFeat w.o. GEM trained on the same schedule, and ALIKE-N
(GEM off, its published weights: the common start of both). Columns: Rep, MS, MMA@3, MHA@3, parameters (M).
"""

from __future__ import annotations

import argparse

import torch
from shared_paths import add_path_flags

import glfeat
from glfeat.data import alike_n_checkpoint
from glfeat.evaluation import evaluate_hpatches, from_model


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--with-gem", default="default", help="checkpoint of GLFeat with GEM (default: shipped)")
    ap.add_argument("--wo-gem", required=True, help="checkpoint of the w.o. GEM variant")
    ap.add_argument("--root", help="folder of sequences (default: DATA/homography)")
    ap.add_argument("--threshold", type=float, default=3.0)
    ap.add_argument("--max-keypoints", type=int, default=5000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--preset", help="extract every model with this preset's scales (default: single scale)")
    add_path_flags(ap)
    args = ap.parse_args(argv)
    root = args.root or str(args.data / "homography")
    alike = alike_n_checkpoint(args.shared_weights)
    scales = glfeat.preset(args.preset).scales if args.preset else (1.0,)
    torch.set_num_threads(args.threads)
    models = {
        "w. GEM": glfeat.GLFeat.from_pretrained(args.with_gem, device="cpu"),
        "w.o. GEM": glfeat.GLFeat.from_pretrained(args.wo_gem, device="cpu"),
        "ALIKE-N (start)": glfeat.GLFeat.from_pretrained(alike, device="cpu"),
    }
    extractors = {name: from_model(name, m, args.max_keypoints, scales=scales) for name, m in models.items()}
    res = evaluate_hpatches(root, extractors, threshold=args.threshold)
    t = args.threshold
    print(f"HPatches protocol on {root}, {t:g} px, up to {args.max_keypoints} keypoints, scales {scales}")
    print(f"{'method':<18}{'gem':>5}{'Rep':>8}{'MS':>8}{f'MMA@{t:g}':>9}{f'MHA@{t:g}':>9}{'Params (M)':>12}")
    for name, m in models.items():
        o = res["methods"][name]["overall"]
        params = glfeat.count_parameters(m) / 1e6
        print(f"{name:<18}{m.config.gem!s:>5}{o['Rep']:>8.4f}{o['MS']:>8.4f}{o['MMA@t']:>9.2%}{o['MHA@t']:>9.2%}"
              f"{params:>12.4f}")  # fmt: skip


if __name__ == "__main__":
    main()
