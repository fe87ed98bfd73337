"""The same DDPG update as `cargo bench -p crl-learner --bench update`, in PyTorch, for a
side-by-side ratio. Not needed by CI.

Same shapes (obs 10, action 3, hidden [400, 300, 200] ReLU, tanh actor, linear critic on the
concatenated state and action), batch 128, Adam lr 1e-3 without weight decay, gamma 0.99,
tau 0.001, in the same order: target, critic step, actor step through the updated critic, soft
update. Prints the median and p90 per update.

    python3 bench/torch_update.py [--threads 1] [--reps 300] [--adam plain|foreach|fused]

`--adam` picks torch.optim.Adam's implementation: the per-parameter loop (`plain`, the CPU
default), the multi-tensor one (`foreach`) or the single fused kernel (`fused`), so the ratio can
be taken against PyTorch's fastest.
"""
import argparse
import time

import torch
from torch import nn


def mlp(inp, out, tanh):
    layers, prev = [], inp
    for h in (400, 300, 200):
        layers += [nn.Linear(prev, h), nn.ReLU()]
        prev = h
    layers.append(nn.Linear(prev, out))
    if tanh:
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--adam", choices=("plain", "foreach", "fused"), default="plain")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    obs_dim, act_dim, n, gamma, tau = 10, 3, 128, 0.99, 0.001
    actor, critic = mlp(obs_dim, act_dim, True), mlp(obs_dim + act_dim, 1, False)
    actor_t, critic_t = mlp(obs_dim, act_dim, True), mlp(obs_dim + act_dim, 1, False)
    actor_t.load_state_dict(actor.state_dict())
    critic_t.load_state_dict(critic.state_dict())
    adam = {"plain": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}[args.adam]
    a_opt = torch.optim.Adam(actor.parameters(), lr=1e-3, **adam)
    c_opt = torch.optim.Adam(critic.parameters(), lr=1e-3, **adam)
    idx = torch.arange(n * obs_dim, dtype=torch.float32)
    obs = torch.sin(idx * 0.37).reshape(n, obs_dim)
    nxt = torch.sin(idx * 0.41).reshape(n, obs_dim)
    act = torch.cos(torch.arange(n * act_dim, dtype=torch.float32) * 0.11).reshape(n, act_dim)
    rew = -(torch.arange(n, dtype=torch.float32) / n).reshape(n, 1)
    term = (torch.arange(n) % 50 == 0).float().reshape(n, 1)

    def update():
        with torch.no_grad():
            y = rew + gamma * (1 - term) * critic_t(torch.cat([nxt, actor_t(nxt)], 1))
        q = critic(torch.cat([obs, act], 1))
        c_loss = ((q - y) ** 2).mean()
        c_opt.zero_grad(set_to_none=True)
        c_loss.backward()
        c_opt.step()
        a_loss = -critic(torch.cat([obs, actor(obs)], 1)).mean()
        a_opt.zero_grad(set_to_none=True)
        a_loss.backward()
        a_opt.step()
        with torch.no_grad():
            for t, s in ((actor_t, actor), (critic_t, critic)):
                for pt, ps in zip(t.parameters(), s.parameters()):
                    pt.mul_(1 - tau).add_(ps, alpha=tau)

    for _ in range(20):
        update()
    times = []
    for _ in range(args.reps):
        t0 = time.perf_counter()
        update()
        times.append(time.perf_counter() - t0)
    times.sort()
    med, p90 = times[len(times) // 2], times[len(times) * 9 // 10]
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.adam} Adam: update median {med * 1e3:.2f} ms  p90 {p90 * 1e3:.2f} ms  ({1 / med:.0f} updates/s)")


if __name__ == "__main__":
    main()
