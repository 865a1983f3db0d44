"""Why models/transformer.py and the composed Mish exist: CPU timings against torch's own.

    python benchmarks/bench_transformer.py [--threads 2] [--repeats 5]

1. The StateEncoder's transformer (2 layers, d_model 256, 8 heads, feed-forward 1024,
   dropout 0.1, pre-norm, GELU) on a batch of 256 scenes x 83 tokens, 23 of them padding
   (`--scenes`, `--tokens`, `--padded`), forward + backward in training mode:
   `nn.TransformerEncoder` vs `models.transformer.TransformerEncoder` (fast dropout), and ours
   under bfloat16 autocast; forward in eval mode.
2. Mish on (20, 512) and (1280, 512) float32, one thread: `F.mish` vs x * tanh(softplus(x))
   (the denoiser's sampling path).
Medians over `--repeats`; prints a table.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from models.transformer import TransformerEncoder

from _cli import parser


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def transformer_rows(repeats: int, scenes: int = 256, tokens: int = 83, padded: int = 23
                     ) -> list[tuple[str, float]]:
    torch.manual_seed(0)
    x = torch.randn(scenes, tokens, 256)
    pad = torch.zeros(scenes, tokens, dtype=torch.bool)
    pad[:, tokens - padded:] = True
    layer = nn.TransformerEncoderLayer(256, 8, 1024, 0.1, activation="gelu", batch_first=True,
                                       norm_first=True)
    ref = nn.TransformerEncoder(layer, 2, norm=nn.LayerNorm(256), enable_nested_tensor=False)
    ours = TransformerEncoder(256, 8, 1024, 2, 0.1)

    def train_step(call: Callable[[], torch.Tensor]) -> Callable[[], None]:
        return lambda: call()[:, 0].sum().backward()

    rows = [("nn.TransformerEncoder, train fwd+bwd", _median_ms(
                train_step(lambda: ref(x, src_key_padding_mask=pad)), repeats)),
            ("models.transformer, train fwd+bwd", _median_ms(
                train_step(lambda: ours(x, pad)), repeats))]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        rows.append(("models.transformer, train fwd+bwd, bf16 autocast",
                     _median_ms(train_step(lambda: ours(x, pad)), repeats)))
    ref.eval()
    ours.eval()
    with torch.no_grad():
        rows.append(("nn.TransformerEncoder, eval fwd",
                     _median_ms(lambda: ref(x, src_key_padding_mask=pad), repeats)))
        rows.append(("models.transformer, eval fwd", _median_ms(lambda: ours(x, pad), repeats)))
    return rows


def mish_rows(repeats: int) -> list[tuple[str, float]]:
    torch.set_num_threads(1)
    rows = []
    for shape in ((20, 512), (1280, 512)):
        h = torch.randn(*shape)
        n = 200 if shape[0] < 100 else 20
        loop = lambda f: (lambda: [f() for _ in range(n)])  # noqa: E731
        rows.append((f"F.mish {shape}, 1 thread, per call",
                     _median_ms(loop(lambda: F.mish(h)), repeats) / n))
        rows.append((f"x*tanh(softplus(x)) {shape}, 1 thread, per call",
                     _median_ms(loop(lambda: h * torch.tanh(F.softplus(h))), repeats) / n))
    return rows


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--threads", type=int, default=2, help="torch threads of section 1")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per row (median)")
    ap.add_argument("--scenes", type=int, default=256, help="batch of section 1")
    ap.add_argument("--tokens", type=int, default=83, help="tokens per scene")
    ap.add_argument("--padded", type=int, default=23, help="of which padding")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"# bench_transformer: torch {torch.__version__}, {args.threads} threads "
          f"(Mish: 1 thread), medians of {args.repeats}\n")
    print("| what | ms |\n|---|---:|")
    rows = transformer_rows(args.repeats, args.scenes, args.tokens, args.padded)
    for name, ms in rows + mish_rows(args.repeats):
        print(f"| {name} | {ms:.3f} |")


if __name__ == "__main__":
    main()
