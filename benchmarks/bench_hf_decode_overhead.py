"""Per-token host overhead of decoding with the hf planner: a model as deep as Qwen3-VL-4B (36 layers) but
only 64 wide, so a decode step's time is almost all Python / kernel-launch work, not arithmetic.

Measured side by side on the same prompt: plain ``generate`` through the LoRA-wrapped model, the same
with the adapter disabled (peft's wrappers bypassed), and robosteer's decode loop (``decode=graph``; eager
here, a CUDA graph on CUDA) through the LoRA-wrapped model, all forced to decode every token
(``min_new_tokens``; the planner's own ``generate`` stops at the end token, so it is not timed here); per-token cost = (time for
``--new-tokens`` + 1 tokens - time for 1 token) / ``--new-tokens``. On a GPU this is the floor a decode step
pays before any arithmetic (what CUDA graphs remove).

Usage: python benchmarks/bench_hf_decode_overhead.py [--layers 36] [--json benchmarks/results/hf_decode_overhead.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
from robosteer.bench.hf_workload import memer_requests, plain_generate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layers", type=int, default=36)
    ap.add_argument("--new-tokens", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/hf_decode_overhead.json"))
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from transformers import Qwen3VLForConditionalGeneration

    from robosteer.planners.hf import HFConfig, HFPlanner
    from robosteer.planners.hf.tiny import SPECIALS, build_tokenizer, preprocessor_config, tiny_config

    device = "cuda" if torch.cuda.is_available() else "cpu"
    tok = build_tokenizer()
    cfg = tiny_config("qwen3-vl", len(tok), {s: tok.convert_tokens_to_ids(s) for s in SPECIALS}, hidden=64,
                      layers=a.layers)
    torch.manual_seed(0)
    model = Qwen3VLForConditionalGeneration._from_config(cfg, dtype=torch.float32, attn_implementation="sdpa")
    pl = HFPlanner.from_parts(model.eval(), tok, preprocessor_config("qwen3-vl"),
                              HFConfig(model="(random, 64 wide)", image_size=64)).to(device)
    reqs = memer_requests(1)

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    def clock(fn, reps: int = 3) -> float:
        fn()
        sync()
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        sync()
        return (time.perf_counter() - t0) / reps

    def disabled(n):
        with pl.model.disable_adapter():
            return plain_generate(pl, reqs, n)

    def decode_loop(n):
        from robosteer.planners.hf.sampling import _Pick

        pick = _Pick(False, 1.0, None, pl._gen, pl.banned)
        with torch.no_grad():
            index = pl._distinct(reqs, share=False)
            inputs, cache, prefix, last = pl._prefill(reqs, index)
            sel = torch.tensor(index, device=pl.device)
            pos = last.to(pl.device)[sel]
            loop = pl._decode_loop()
            loop.prepare(inputs["input_ids"][sel, -1], prefix[sel], cache, sel, pos, n)
            loop.decode(pick.choose, eos=[])  # no end token: exactly n steps
        return pick.ids

    paths = {"plain_generate_lora": lambda n: plain_generate(pl, reqs, n),
             "plain_generate_adapter_disabled": disabled,
             "robosteer_decode_loop_lora": decode_loop}
    out = {"device": torch.cuda.get_device_name() if device == "cuda" else "cpu", "layers": a.layers,
           "decode_loop_cuda_graph": device == "cuda",
           "new_tokens": a.new_tokens, "threads": a.threads, "ms_per_token": {}}
    for name, fn in paths.items():
        one = clock(lambda: fn(1))
        many = clock(lambda: fn(a.new_tokens + 1))
        out["ms_per_token"][name] = 1000 * (many - one) / a.new_tokens
        print(f"{name:34s} {out['ms_per_token'][name]:6.1f} ms a token", flush=True)
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
