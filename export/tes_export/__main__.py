"""``python -m tes_export <command>``: export, flops, synth, train, ... (each module has ``main(argv)``)."""

import importlib
import sys

COMMANDS = {
    "export": ("tes_export.export", "export one step to ONNX with weights and a golden clip"),
    "flops": ("tes_export.flops", "parameters and multiply-adds per frame"),
    "synth": ("tes_export.synth", "generate synthetic stereo event sequences (DSEC layout)"),
    "train": ("tes_export.train", "train TES (4-frame clips, stereo + flow losses)"),
    "evaluate": ("tes_export.evaluate", "disparity on the held-out scene families, with constant and single-frame baselines"),
    "evalflow": ("tes_export.evalflow", "stereoscopic-flow end-point error against synthetic ground truth"),
    "ablation": ("tes_export.ablation", "train and evaluate the ablation table on synthetic data"),
}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print("usage: python -m tes_export <command> [options]\n\ncommands:")
        for name, (_, help_) in COMMANDS.items():
            print(f"  {name:10s} {help_}")
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nerror: unknown command {argv[0]!r}", file=sys.stderr)
            return 2
        return 0
    module = importlib.import_module(COMMANDS[argv[0]][0])
    return module.main(argv[1:]) or 0


if __name__ == "__main__":
    sys.exit(main())
