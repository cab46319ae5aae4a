"""Inference latency at batch 1: HybridFlow (2 NFE) against DDIM-16 (16 NFE) (issue 8).

Four interleaved comparisons, each at every requested torch thread count:

1. the generator alone: ``samplers.hybridflow`` vs ``samplers.ddim(steps=16)`` on the same
   ``nets.default_network`` (low-dim sizes ``Da = 7``, ``H = 16``, cond ``2 x 19``), plus one
   bare network call; the ideal ratio is 16 / 2 = 8x;
2. the samplers' own cost: the same samplers around a network that costs nothing
   (``u = z``), i.e. what a sampler adds per chunk besides its network calls;
3. the whole policy, ``Policy.predict_action_chunk`` (normalisation, encoder, noise, sampler,
   unnormalisation) for a low-dim and an image ``lift`` policy built with
   ``Policy.from_dataset`` on a few scripted demonstrations (MeanFlow objective with
   HybridFlow vs DDPM objective with DDIM-16: the same encoder and network architecture);
4. the whole policy at the ``full`` training preset's shape (issue 17), the residual MLP 256 x 4
   (untrained): a low-dim lift policy; the Table 1 image policy of the ``full`` profile (its
   ``obs_exclude`` cameras left out, its ``image_encoder`` CNN: ``cache.train_config`` of
   ``pick_place_color``); and the frozen-encoder design, a policy trained on cached keypoint
   features (``paper_repro.robot.features``) composed with a frozen ``encoders.KeypointNet`` of the
   ``PretrainConfig()`` defaults (randomly initialised: the latency does not depend on the
   weights), so the encoder runs inside the timed ``predict_action_chunk``; "encoder only"
   is its cost per chunk (image normalisation included) and "network call" one call of the
   MLP at batch 1.

Control rate = 1 / latency per chunk (one chunk per control step at batch 1). ``--compile``
adds ``torch.compile``-d networks to comparison 1.

    .venv/bin/python benchmarks/bench_inference.py
    .venv/bin/python benchmarks/bench_inference.py --threads 1 2 --json out.json
    .venv/bin/python benchmarks/bench_inference.py --policy-net mlp   # comparison 4 only
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch
from _timing import interleave, print_table, summarize, write_json

from paper_repro.core import data, nets, samplers
from paper_repro.core.config import TRAIN, SamplingConfig
from paper_repro.core.encoders import KeypointNet
from paper_repro.core.policy import Policy
from paper_repro.experiments import cache
from paper_repro.experiments.profiles import PROFILES
from paper_repro.robot import demos, features
from paper_repro.robot.pretrain import PretrainConfig

DA, H, COND = 7, 16, 38
LOWDIM_KEYS = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"]
IMAGE_KEYS = ["agentview_image", "robot0_eye_in_hand_image", "robot0_eef_pos",
              "robot0_eef_quat", "robot0_gripper_qpos"]


def generator_variants(compile_: bool) -> tuple[dict, dict]:
    torch.manual_seed(0)
    net = nets.default_network(DA, H, COND).eval()
    z1, cond = torch.randn(1, H, DA), torch.randn(1, COND)
    r, t = torch.zeros(1), torch.ones(1)
    nets_ = {"": net}
    info = {}
    if compile_:
        t0 = time.perf_counter()
        nets_[" [compiled]"] = compiled = torch.compile(net, dynamic=False)
        with torch.inference_mode():  # compile the (only) shapes the samplers use
            samplers.hybridflow(compiled, z1, cond)
        info["compile_s"] = time.perf_counter() - t0
        with torch.inference_mode():
            diff = samplers.hybridflow(compiled, z1, cond) - samplers.hybridflow(net, z1, cond)
        info["compiled_max_abs_diff"] = diff.abs().max().item()
    variants = {}
    for tag, m in nets_.items():
        variants[f"hybridflow{tag}"] = lambda m=m: samplers.hybridflow(m, z1, cond)
        variants[f"ddim-16{tag}"] = lambda m=m: samplers.ddim(m, z1, cond, steps=16)
        variants[f"network call{tag}"] = torch.inference_mode()(lambda m=m: m(z1, r, t, cond))
    return variants, info


def overhead_variants() -> dict:
    z1, cond = torch.randn(1, H, DA), torch.randn(1, COND)

    def free(z, r, t, c):
        return z

    return {"hybridflow": lambda: samplers.hybridflow(free, z1, cond),
            "ddim-16": lambda: samplers.ddim(free, z1, cond, steps=16)}


def lift_episodes(tmp: str, obs_kind: str, keys: list[str]) -> list[dict]:
    """Two scripted lift demonstrations (collected once per ``tmp``)."""
    path = f"{tmp}/lift_{obs_kind}.hdf5"
    if not os.path.exists(path):
        demos.collect("lift", 2, path, obs=obs_kind)
    return data.read_episodes(path, keys)


def policy_variants(tmp: str) -> dict[str, tuple[dict, int]]:
    """``{obs kind: (variants, cond_dim)}``: ``predict_action_chunk`` of a low-dim and an
    image lift policy (untrained weights: the latency does not depend on them)."""
    groups = {}
    for obs_kind, keys in (("low_dim", LOWDIM_KEYS), ("image", IMAGE_KEYS)):
        variants = {}
        episodes = lift_episodes(tmp, obs_kind, keys)
        obs = {k: torch.as_tensor(episodes[0]["obs"][k][None, :2]) for k in keys}  # (1, To, ..)
        for objective, sampler in (("meanflow", "hybridflow"), ("ddpm", "ddim")):
            torch.manual_seed(0)
            policy = Policy.from_dataset(episodes, keys, objective, chunk_horizon=H,
                                         n_obs_steps=2)
            name = sampler + ("-16" if sampler == "ddim" else "")
            variants[name] = (lambda p=policy, s=sampler, o=obs:
                              p.predict_action_chunk(o, SamplingConfig(s, 16)))
        variants["encoder only"] = torch.inference_mode()(
            lambda p=policy, o=obs: p.encoder(p.normalizer.normalize_obs(o)))
        groups[obs_kind] = (variants, policy.encoder.cond_dim)
    return groups


def full_preset_variants(tmp: str) -> dict[str, tuple[dict, int]]:
    """Comparison 4: ``{name: (variants, cond_dim)}`` for a low-dim lift policy of the
    ``full`` preset's MLP and the frozen-encoder image policy (see the module docstring)."""
    make_net = TRAIN["full"].net.build
    groups = {}
    episodes = lift_episodes(tmp, "low_dim", LOWDIM_KEYS)
    obs = {k: torch.as_tensor(episodes[0]["obs"][k][None, :2]) for k in LOWDIM_KEYS}
    groups["low_dim, full MLP"] = _objective_pair(episodes, LOWDIM_KEYS, make_net, obs)

    table1 = cache.train_config(PROFILES["full"], "pick_place_color", "meanflow", 0)
    keys = [k for k in IMAGE_KEYS if k not in table1.obs_exclude]
    episodes = lift_episodes(tmp, "image", keys)
    obs = {k: torch.as_tensor(episodes[0]["obs"][k][None, :2]) for k in keys}
    cams = [k for k in keys if data.is_image_key(k)]
    groups[f"image, Table 1 end-to-end CNN ({len(cams)} camera(s)) + full MLP"] = \
        _objective_pair(episodes, keys, make_net, obs, encoder_kwargs=table1.image_encoder)

    pre = PretrainConfig()
    torch.manual_seed(pre.seed)
    keypoints = KeypointNet(pre.net).eval()
    episodes = lift_episodes(tmp, "image", IMAGE_KEYS)
    cams = [k for k in IMAGE_KEYS if data.is_image_key(k)]
    feature_keys = [data.feature_map_key(k) if k in cams else k for k in IMAGE_KEYS]
    cached = [{**ep, "obs": {data.feature_map_key(k) if k in cams else k:
                             features.encode_maps(keypoints, v) if k in cams else v
                             for k, v in ep["obs"].items()}} for ep in episodes]
    image_shape = episodes[0]["obs"][cams[0]].shape[1:]
    obs = {k: torch.as_tensor(episodes[0]["obs"][k][None, :2]) for k in IMAGE_KEYS}
    groups[f"image, frozen KeypointNet ({len(cams)} cameras) + full MLP"] = _objective_pair(
        cached, feature_keys, make_net, obs,
        lambda p: features.compose_policy(p, keypoints, image_shape).eval())
    return groups


def _objective_pair(episodes, keys, make_net, obs, compose=None,
                    encoder_kwargs=None) -> tuple[dict, int]:
    """HybridFlow (MeanFlow objective) and DDIM-16 (DDPM objective) chunks of two policies
    with the same architecture, the encoder alone and one network call. Each chunk follows,
    in the rotated order, a variant that ran the other policy's modules, so both start from
    the same (cold) caches."""
    made = {}
    for objective in ("meanflow", "ddpm"):
        torch.manual_seed(0)
        policy = Policy.from_dataset(episodes, keys, objective, chunk_horizon=H, n_obs_steps=2,
                                     make_net=make_net, encoder_kwargs=encoder_kwargs).eval()
        made[objective] = compose(policy) if compose else policy
    mean, ddpm = made["meanflow"], made["ddpm"]
    z, t = torch.randn(1, H, ddpm.action_dim), torch.ones(1)
    cond = torch.randn(1, ddpm.encoder.cond_dim)
    hybrid, ddim16 = SamplingConfig("hybridflow"), SamplingConfig("ddim", 16)
    variants = {
        "hybridflow": lambda: mean.predict_action_chunk(obs, hybrid),
        "encoder only": torch.inference_mode()(
            lambda: mean.encoder(mean.normalizer.normalize_obs(obs))),
        "ddim-16": lambda: ddpm.predict_action_chunk(obs, ddim16),
        "network call": torch.inference_mode()(lambda: ddpm.net(z, t, t, cond)),
    }
    return variants, ddpm.encoder.cond_dim


def hz(summary: dict, name: str) -> float:
    return 1e3 / summary[name]["median_ms"]


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--reps", type=int, default=60)
    ap.add_argument("--compile", action="store_true", help="also time torch.compile-d networks")
    ap.add_argument("--no-policy", action="store_true",
                    help="skip comparisons 3 and 4 (MuJoCo demos)")
    ap.add_argument("--policy-net", choices=("unet", "mlp", "both"), default="both",
                    help="whole policies of comparison 3 (unet), 4 (mlp) or both")
    ap.add_argument("--json", help="also write the results (with provenance) to this file")
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        policies = {}
        if not args.no_policy and args.policy_net in ("unet", "both"):
            policies |= policy_variants(tmp)
        if not args.no_policy and args.policy_net in ("mlp", "both"):
            policies |= full_preset_variants(tmp)
        for threads in args.threads:
            torch.set_num_threads(threads)
            gen, info = generator_variants(args.compile)
            res = {"threads": threads, "reps": args.reps, **info}
            res["generator"] = summarize(interleave(gen, args.reps), "hybridflow")
            res["sampler_overhead"] = summarize(interleave(overhead_variants(), 5 * args.reps),
                                                "hybridflow")
            head = f"batch 1, {threads} thread(s), {args.reps} reps"
            print_table(f"generator (default_network, Da={DA}, H={H}, cond {COND}), {head}",
                        res["generator"], "hybridflow")
            print_table(f"sampler overhead (a free network), {head}", res["sampler_overhead"],
                        "hybridflow")
            for kind, (variants, cond_dim) in policies.items():
                p = res[f"policy {kind}"] = summarize(interleave(variants, args.reps),
                                                     "hybridflow")
                print_table(f"Policy.predict_action_chunk, lift {kind} (cond {cond_dim}), "
                            f"{head}", p, "hybridflow")
                print(f"  {kind} policy: hybridflow {hz(p, 'hybridflow'):.1f} Hz, ddim-16 "
                      f"{hz(p, 'ddim-16'):.1f} Hz")
                enc = p["encoder only"]["median_ms"]
                print(f"  encoder: {enc:.3f} ms per chunk, {enc / p['hybridflow']['median_ms']:.1%}"
                      f" of a HybridFlow chunk, {enc / p['ddim-16']['median_ms']:.1%} of a "
                      f"DDIM-16 one")
            g = res["generator"]
            print(f"  generator: hybridflow {hz(g, 'hybridflow'):.1f} Hz, ddim-16 "
                  f"{hz(g, 'ddim-16'):.1f} Hz (paper: 52 Hz on an NVIDIA Jetson AGX Thor)")
            for key in ("compile_s", "compiled_max_abs_diff"):
                if key in res:
                    print(f"  {key}: {res[key]:.3g}")
            results.append(res)
    write_json(args.json, results, benchmark="bench_inference")
    return results


if __name__ == "__main__":
    main()
