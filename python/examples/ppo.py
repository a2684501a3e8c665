"""PPO on action chunks in PyTorch, trained through a running liftrl pipeline.

    liftrl train --learner external --name ext          # terminal 1: workers + actor, waits
    python python/examples/ppo.py runs/ext              # terminal 2: this learner

One file, CleanRL-sized. Each iteration it takes the segments the workers and the actor wrote
(``liftrl.attach``: numpy views of the shared memory), copies them once into torch tensors,
runs liftrl's PPO (the run's ``[ppo]`` settings): chunk-level GAE with the time-out bootstrap,
advantages normalised over the batch, clipped surrogate on the chunk's log π, clipped value
loss, an entropy bonus per control step, Adam with gradient-norm clipping, then the observation
normaliser absorbs the iteration's observations. The new weights go back with
``push_weights``; the actor hot-swaps them while the workers keep stepping.

What it leaves out of liftrl's learner: the adaptive-KL learning rate, separate actor and
critic rates (one Adam at ``ppo.actor_lr``), the actor freeze and ramp of seed 1. Its
optimiser's state lives in this process; ``--resume`` starts a fresh Adam from the last
checkpoint's weights.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

import liftrl
from liftrl.torch import ActorCritic


def chunk_gae(rew, steps, term, trunc, values, last_values, gamma, lam):
    """liftrl's chunk-level GAE (learner/src/ppo.rs `chunk_gae`), arrays (S, T, E)."""
    adv = torch.zeros_like(rew)
    next_adv = torch.zeros_like(last_values)
    next_value = last_values
    for t in reversed(range(rew.shape[1])):
        disc = gamma ** steps[:, t]
        done = ((term[:, t] > 0.5) | (trunc[:, t] > 0.5)).float()
        r = rew[:, t] + (trunc[:, t] > 0.5).float() * disc * values[:, t]
        delta = r + disc * next_value * (1 - done) - values[:, t]
        adv[:, t] = next_adv = delta + disc * lam * (1 - done) * next_adv
        next_value = values[:, t]
    return adv, adv + values


def update_obs_norm(model, obs, count):
    """Merges the batch's statistics into the normaliser (Chan et al.); returns the new count."""
    x = obs.reshape(-1, obs.shape[-1]).double()
    n, m, v = x.shape[0], x.mean(0), x.var(0, unbiased=False)
    mean, var = model.obs_norm.mean.double(), model.obs_norm.var.double()
    tot = count + n
    delta = m - mean
    new_mean = mean + delta * n / tot
    new_var = (var * count + v * n + delta**2 * count * n / tot) / tot
    model.obs_norm.mean.copy_(new_mean.float())
    model.obs_norm.var.copy_(new_var.float())
    return tot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", help="the run started with `liftrl train --learner external`")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: pipeline.learner_threads)")
    args = ap.parse_args()

    with liftrl.attach(args.run_dir) as run:
        ppo, pipe = run.config["ppo"], run.config["pipeline"]
        torch.set_num_threads(args.threads or pipe["learner_threads"])
        torch.manual_seed(run.config["run"]["seed"])
        model = ActorCritic.from_flat(run.model_config, run.weights(), run.layout)
        opt = torch.optim.Adam(model.parameters(), lr=ppo["actor_lr"], eps=1e-8)
        k = run.model_config["chunk_len"]
        norm_count = 1e4  # the pretrained/initial statistics weigh as 1e4 observations
        print(f"attached to {args.run_dir} at iteration {run.iteration} of {run.iterations}")
        t0, steps0 = time.perf_counter(), run.env_steps
        for segments in run:
            # The one copy: shared memory → contiguous tensors; the segments are released here.
            b = {key: torch.from_numpy(v) for key, v in liftrl.stack(segments).items()}
            del segments
            obs, act = b["obs"], b["actions"]  # (S, T+1, E, 36), (S, T, E, k, 8)
            with torch.no_grad():
                _, last_v = model.encode(obs[:, -1].reshape(-1, obs.shape[-1]))
            adv, ret = chunk_gae(
                b["rewards"], b["env_steps"], b["terminated"], b["truncated"], b["values"],
                last_v.view(obs.shape[0], -1), ppo["gamma"], ppo["lam"],
            )
            flat = lambda x: x.reshape(-1, *x.shape[3:])  # noqa: E731  (S, T, E, …) → (N, …)
            o, a = flat(obs[:, :-1]), flat(act)
            logp_old, v_old, adv, ret = flat(b["logp"]), flat(b["values"]), flat(adv), flat(ret)
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            n = o.shape[0]
            mb = math.ceil(n / ppo["minibatches"])
            sums = dict(pl=0.0, vl=0.0, ent=0.0, kl=0.0, clip=0.0, gn=0.0, m=0)
            for _ in range(ppo["epochs"]):
                for idx in torch.randperm(n).split(mb):
                    _, log_std, v, _, logp = model(o[idx], a[idx])
                    log_ratio = logp - logp_old[idx]
                    ratio = log_ratio.exp()
                    pl = torch.max(-adv[idx] * ratio, -adv[idx] * ratio.clamp(1 - ppo["clip"], 1 + ppo["clip"])).mean()
                    if ppo["clipped_value_loss"]:
                        vc = v_old[idx] + (v - v_old[idx]).clamp(-ppo["clip"], ppo["clip"])
                        vl = torch.max((v - ret[idx]) ** 2, (vc - ret[idx]) ** 2).mean()
                    else:
                        vl = ((v - ret[idx]) ** 2).mean()
                    # Entropy of the chunk's Gaussians per control step.
                    ent = (log_std + 0.5 * math.log(2 * math.pi * math.e)).sum((1, 2)).mean() / k
                    loss = pl + ppo["value_coef"] * vl - ppo["entropy_coef"] * ent
                    opt.zero_grad()
                    loss.backward()
                    gn = torch.nn.utils.clip_grad_norm_(model.parameters(), ppo["max_grad_norm"])
                    opt.step()
                    with torch.no_grad():
                        sums["kl"] += ((ratio - 1) - log_ratio).mean().item()
                        sums["clip"] += ((ratio - 1).abs() > ppo["clip"]).float().mean().item()
                    sums["pl"] += pl.item()
                    sums["vl"] += vl.item()
                    sums["ent"] += ent.item() * k
                    sums["gn"] += gn.item()
                    sums["m"] += 1
                    run.pump()  # keep the workers' queues moving during the update
            with torch.no_grad():
                norm_count = update_obs_norm(model, obs[:, :-1], norm_count)
            m = max(sums["m"], 1)
            version = run.push_weights(
                model.to_flat(run.layout),
                stats={
                    "loss/policy": sums["pl"] / m,
                    "loss/value": sums["vl"] / m,
                    "loss/entropy": sums["ent"] / m,
                    "loss/approx_kl": sums["kl"] / m,
                    "loss/clip_fraction": sums["clip"] / m,
                    "loss/grad_norm": sums["gn"] / m,
                    "lr/actor": ppo["actor_lr"],
                    "lr/critic": ppo["actor_lr"],
                },
            )
            rate = (run.env_steps - steps0) / (time.perf_counter() - t0)
            print(f"iteration {version}/{run.iterations}: {run.env_steps} env steps, {rate:.0f} env-steps/s", flush=True)


if __name__ == "__main__":
    main()
