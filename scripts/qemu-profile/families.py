"""Per-frame aarch64 instructions by op family, from two by_symbol.c reports.

    python3 families.py ONE THREE MODEL PLAN CPU [--functions N] [--frames F]

ONE and THREE are the plugin's output for `bench --iters 1` and `--iters 3`; per frame is their
difference halved, symbol by symbol (`--frames F`: the second run did F more frames, default 2). Prints markdown table rows (model, plan, CPU, family,
instructions, share, SDOT, FMLA); with --functions N, the N costliest functions after them.
"""
import collections
import re
import subprocess
import sys

# First match wins; patterns are read against demangled names. Code without an ELF symbol
# (tract's hand-written assembly kernels, libc through the PLT) is reported as such.
FAMILIES = [
    ("attention (f32, edge-depth)", r"edge_depth_kernels::(neon::)?attention"),
    ("int8 convolution (edge-depth)", r"edge_depth_kernels::(neon::conv|conv::)"),
    ("int8 matrix product (edge-depth)", r"edge_depth_kernels::(neon::linear|linear::)"),
    ("activation quantization (edge-depth)", r"edge_depth_kernels::(neon::quantize|quantize)"),
    ("resize (edge-depth)", r"edge_depth_kernels::resize"),
    ("norms (edge-depth)", r"edge_depth_kernels::norm"),
    ("GELU (edge-depth)", r"edge_depth_kernels::gelu"),
    ("other edge-depth kernels (thread splits with their inlined bodies)", r"edge_depth_kernels::"),
    ("tract im2col", r"lazy_im2col|im2col"),
    ("tract packing", r"tract_linalg::frame::pack"),
    ("tract element-wise and other linalg", r"tract_linalg"),
    ("tract graph ops (pad, copies, plan)", r"tract_core|tract_data|tract_onnx|ndarray"),
    ("no symbol: tract's assembly kernels, libc", r"^\?$"),
]


def load(path):
    counts = collections.defaultdict(lambda: [0, 0, 0])
    with open(path) as f:
        for line in f:
            parts = line.rstrip("\n").split(" ", 4)
            if len(parts) != 5 or parts[0] != "sym":
                continue
            c = counts[parts[4]]
            for i in range(3):
                c[i] += int(parts[1 + i])
    return counts


def demangle(names):
    try:
        out = subprocess.run(["c++filt"], input="\n".join(names), capture_output=True,
                             text=True, check=True).stdout.split("\n")
    except (OSError, subprocess.CalledProcessError):
        out = list(names)
    return {n: re.sub(r"::h[0-9a-f]{16}$", "", d or n) for n, d in zip(names, out)}


def main():
    args = sys.argv[1:]
    options = {"--functions": 0, "--frames": 2}
    for flag in options:
        if flag in args:
            i = args.index(flag)
            options[flag] = int(args[i + 1])
            del args[i:i + 2]
    functions, frames = options["--functions"], options["--frames"]
    one, three, model, plan, cpu = args
    a, b = load(one), load(three)
    names = sorted(set(a) | set(b))
    per = {n: [(b[n][i] - a[n][i]) / frames for i in range(3)] for n in names}
    readable = demangle(names)
    total = sum(v[0] for v in per.values()) or 1
    families = collections.OrderedDict((f, [0, 0, 0]) for f, _ in FAMILIES)
    families["other (std, allocator)"] = [0, 0, 0]
    for n, v in per.items():
        family = next((f for f, p in FAMILIES if re.search(p, readable[n])), "other (std, allocator)")
        for i in range(3):
            families[family][i] += v[i]
    for f, (insns, dot, fmla) in sorted(families.items(), key=lambda kv: -kv[1][0]):
        if insns >= 0.0005 * total:
            print(f"| {model} | {plan} | {cpu} | {f} | {insns / 1e6:.1f} M | "
                  f"{100 * insns / total:.1f}% | {dot / 1e6:.1f} M | {fmla / 1e6:.1f} M |")
    if functions:
        print()
        print(f"Costliest functions, {model} {plan} on {cpu} (instructions per frame):")
        print()
        for n, v in sorted(per.items(), key=lambda kv: -kv[1][0])[:functions]:
            print(f"- {v[0] / 1e6:.1f} M ({100 * v[0] / total:.1f}%): `{readable[n][:140]}`")


if __name__ == "__main__":
    main()
