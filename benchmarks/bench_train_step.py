"""Cost of a MeanFlow training step relative to a flow-matching step (issue 8).

A step is the loss (MeanFlow: its ``du/dt`` target included) + backward + AdamW step on the
same network, batch and condition. MeanFlow draws ``r != t`` on a quarter of the batch; only
those rows need the JVP (``t - r = 0`` elsewhere). The benchmark fixes the draws so that
exactly ``round(0.25 B)`` rows have ``r != t`` (the expected count; a step's cost is linear
in it). Variants, interleaved in every repetition:

- ``flow_matching``: ``losses.flow_matching_loss`` (the reference);
- ``meanflow``: ``losses.meanflow_loss`` with the network's tangent-carrying ``net.jvp`` (the
  default path for ``paper_repro.core.nets`` networks);
- ``meanflow[torch.func.jvp]``: the same loss with ``torch.func.jvp`` (the network hidden
  behind a plain function, which has no ``jvp``).

and, on the ``r != t`` rows alone, ``net.jvp`` and ``torch.func.jvp`` against a plain
forward. Networks (low-dim sizes ``Da = 7``, ``H = 16``, cond ``2 x 19``): ``unet`` =
``nets.default_network`` (4.5M parameters), ``mlp`` = the ``full`` training preset's residual
MLP (width 256, depth 4).

    .venv/bin/python benchmarks/bench_train_step.py            # both nets, 1 thread
    .venv/bin/python benchmarks/bench_train_step.py --nets mlp --threads 1 2 --json out.json
"""

from __future__ import annotations

import argparse

import torch
from _timing import interleave, print_table, summarize, write_json

from paper_repro.core import losses, nets

DA, H, COND = 7, 16, 38
RATIO_R_NEQ_T = 0.25


def build(name: str) -> torch.nn.Module:
    if name == "unet":
        return nets.default_network(DA, H, COND)
    return nets.ResidualMLP([H, DA], COND, width=256, depth=4, time_dim=64)


def draws(b: int, gen: torch.Generator):
    """Clean actions, cond, noise and ``(r, t)`` with ``r != t`` on ``round(0.25 b)`` rows."""
    x = torch.rand(b, H, DA, generator=gen) * 2 - 1
    cond = torch.rand(b, COND, generator=gen) * 2 - 1
    noise = torch.randn(b, H, DA, generator=gen)
    r, t = losses.sample_meanflow_times(b, ratio_r_neq_t=1.0, generator=gen)
    keep = torch.arange(b) < round(RATIO_R_NEQ_T * b)
    return x, cond, noise, torch.where(keep, r, t), t


def bench(name: str, batch: int, reps: int) -> dict:
    torch.manual_seed(0)
    net = build(name)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    x, cond, noise, r, t = draws(batch, torch.Generator().manual_seed(0))

    def plain(z, r_, t_, c):  # no .jvp attribute: meanflow_dudt falls back to torch.func.jvp
        return net(z, r_, t_, c)

    def step(loss_fn, model, **kw):
        def run():
            loss, _ = loss_fn(model, x, cond, noise=noise, **kw)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return run

    steps = {
        "flow_matching": step(losses.flow_matching_loss, net, t=t),
        "meanflow": step(losses.meanflow_loss, net, r=r, t=t),
        "meanflow[torch.func.jvp]": step(losses.meanflow_loss, plain, r=r, t=t),
    }
    step_summary = summarize(interleave(steps, reps), "flow_matching")

    sel = r != t
    zs, rs, ts, cs, vs = x[sel], r[sel], t[sel], cond[sel], noise[sel] - x[sel]
    zero, one = torch.zeros_like(rs), torch.ones_like(ts)

    @torch.no_grad()
    def forward():
        net(zs, rs, ts, cs)

    @torch.no_grad()
    def hand():
        net.jvp(zs, rs, ts, cs, vs, zero, one)

    @torch.no_grad()
    def func():
        torch.func.jvp(lambda a, b, c: net(a, b, c, cs), (zs, rs, ts), (vs, zero, one))

    jvp_summary = summarize(interleave({"forward": forward, "net.jvp": hand,
                                        "torch.func.jvp": func}, reps), "forward")
    return {"net": name, "batch": batch, "rows_r_neq_t": int(sel.sum()),
            "params": sum(p.numel() for p in net.parameters()),
            "threads": torch.get_num_threads(), "reps": reps,
            "step": step_summary, "jvp": jvp_summary}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nets", nargs="+", default=["unet", "mlp"], choices=["unet", "mlp"])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--reps", type=int, default=None,
                    help="repetitions (default: 15 for the U-Net, 60 for the MLP)")
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--json", help="also write the results (with provenance) to this file")
    args = ap.parse_args(argv)
    results = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for name in args.nets:
            reps = args.reps or (15 if name == "unet" else 60)
            res = bench(name, args.batch, reps)
            results.append(res)
            head = (f"{name}, batch {args.batch} ({res['rows_r_neq_t']} rows r != t), "
                    f"{threads} thread(s), {reps} reps")
            print_table(f"train step: {head}", res["step"], "flow_matching")
            print_table(f"du/dt on the r != t rows: {head}", res["jvp"], "forward")
    write_json(args.json, results, benchmark="bench_train_step")
    return results


if __name__ == "__main__":
    main()
