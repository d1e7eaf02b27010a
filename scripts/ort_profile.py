#!/usr/bin/env python3
"""Sums up ONNX Runtime profiles (`tes bench --ort-profile DIR`): per graph, the mean time of a
run, then per operator type and the slowest nodes, in ms per run.

    python3 scripts/ort_profile.py DIR/ort-split [--nodes 12]
"""
import argparse
import collections
import glob
import json
import os
import sys


def summarize(path, nodes):
    events = json.load(open(path))
    runs = [e for e in events if e.get("name") == "model_run"]
    if not runs:
        print(f"{os.path.basename(path)}: no runs recorded")
        return
    n = len(runs)
    by_op, by_node, shapes = collections.Counter(), collections.Counter(), {}
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            op, node = e["args"].get("op_name"), e["name"][: -len("_kernel_time")]
            by_op[op] += e["dur"]
            by_node[(node, op)] += e["dur"]
            shapes[node] = e["args"].get("output_type_shape")
    run_ms = sum(r["dur"] for r in runs) / n / 1000
    print(f"{os.path.basename(path)}: {n} runs, {run_ms:.2f} ms a run, nodes {sum(by_op.values()) / n / 1000:.2f} ms")
    for op, us in by_op.most_common():
        print(f"    {op:28s} {us / n / 1000:8.2f}")
    for (node, op), us in by_node.most_common(nodes):
        print(f"        {node[:56]:56s} {op:18s} {us / n / 1000:7.2f}  {shapes[node]}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", help="a directory of ONNX Runtime profile JSON files")
    ap.add_argument("--nodes", type=int, default=12, help="slowest nodes listed per graph")
    args = ap.parse_args()
    files = sorted(glob.glob(os.path.join(args.dir, "*.json")))
    if not files:
        sys.exit(f"no profiles (*.json) in {args.dir}")
    for f in files:
        summarize(f, args.nodes)


if __name__ == "__main__":
    main()
