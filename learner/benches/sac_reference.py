"""The SAC update of learner/src/sac.rs, written in PyTorch eager, for the benchmark.

Same networks (2 x hidden ReLU MLPs: actor -> 2 * act_dim, twin Q and targets),
same tanh-squashed Gaussian with log_std squashed into [-5, 2], same losses and
order (critic step, actor step, alpha step, Polyak update), Adam (PyTorch's
default implementation). It does the same work as ours, no more: the actor's
step computes no gradients of the critics' weights. Reads a JSON object of sizes on stdin, prints one JSON
object with the timing on stdout.
"""
import json
import math
import sys
import time

import torch
from torch import nn


def mlp(i, hidden, o):
    layers, d = [], i
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, o))
    return nn.Sequential(*layers)


def main():
    cfg = json.load(sys.stdin)
    # As the Rust side (learner/src/cpu.rs): subnormals to zero, before the thread pool starts.
    torch.set_flush_denormal(True)
    torch.set_num_threads(cfg["threads"])
    # The same float32 matmul precision as the Rust side ("bf16": oneDNN takes the inputs in bfloat16).
    torch.backends.mkldnn.matmul.fp32_precision = "bf16" if cfg.get("matmul") == "bf16" else "ieee"
    torch.manual_seed(0)
    i, a, hidden, b = cfg["in_dim"], cfg["act_dim"], cfg["hidden"], cfg["batch"]
    actor = mlp(i, hidden, 2 * a)
    q = nn.ModuleList([mlp(i + a, hidden, 1) for _ in range(2)])
    q_t = nn.ModuleList([mlp(i + a, hidden, 1) for _ in range(2)])
    q_t.load_state_dict(q.state_dict())
    for p in q_t.parameters():
        p.requires_grad_(False)
    log_alpha = torch.tensor(math.log(0.2), requires_grad=True)
    opt_actor = torch.optim.Adam(actor.parameters(), lr=3e-3)
    opt_q = torch.optim.Adam(q.parameters(), lr=3e-3)
    opt_alpha = torch.optim.Adam([log_alpha], lr=3e-3)
    gamma, tau, target_entropy, lo, hi = 0.99, 0.01, -float(a), -5.0, 2.0

    def sample(x, noise):
        mean, pre = actor(x).split(a, -1)
        log_std = (pre.tanh() + 1.0) * (0.5 * (hi - lo)) + lo
        u = mean + log_std.exp() * noise
        log_normal = (noise.square() * -0.5 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        log1m_tanh_sq = (-u - torch.nn.functional.softplus(-2.0 * u) + math.log(2.0)) * 2.0
        return u.tanh(), log_normal - log1m_tanh_sq.sum(-1)

    x = torch.randn(b, i)
    next_x = torch.randn(b, i)
    action = torch.rand(b, a) * 2 - 1
    reward = torch.randn(b)

    def update():
        alpha = log_alpha.exp().item()
        with torch.no_grad():
            next_a, next_logp = sample(next_x, torch.randn(b, a))
            xa = torch.cat([next_x, next_a], -1)
            target = reward + (torch.minimum(q_t[0](xa).squeeze(-1), q_t[1](xa).squeeze(-1)) - alpha * next_logp) * gamma
        xa = torch.cat([x, action], -1)
        q1, q2 = q[0](xa).squeeze(-1), q[1](xa).squeeze(-1)
        critic_loss = (q1 - target).square().mean() + (q2 - target).square().mean()
        opt_q.zero_grad()
        critic_loss.backward()
        opt_q.step()
        # The actor's step needs gradients through the critics' inputs, not of
        # their weights (ours computes none): the critics are frozen for it.
        q.requires_grad_(False)
        new_a, logp = sample(x, torch.randn(b, a))
        xa = torch.cat([x, new_a], -1)
        actor_loss = (alpha * logp - torch.minimum(q[0](xa).squeeze(-1), q[1](xa).squeeze(-1))).mean()
        opt_actor.zero_grad()
        actor_loss.backward()
        opt_actor.step()
        q.requires_grad_(True)
        alpha_loss = -(log_alpha * (logp.detach() + target_entropy)).mean()
        opt_alpha.zero_grad()
        alpha_loss.backward()
        opt_alpha.step()
        with torch.no_grad():
            for pt, p in zip(q_t.parameters(), q.parameters()):
                pt.lerp_(p, tau)
        return critic_loss.item()

    for _ in range(cfg["warmup"]):
        update()
    start = time.perf_counter()
    for _ in range(cfg["updates"]):
        update()
    seconds = time.perf_counter() - start
    print(json.dumps({"updates": cfg["updates"], "seconds": seconds, "updates_per_second": cfg["updates"] / seconds,
                      "threads": torch.get_num_threads(), "torch": torch.__version__}))


if __name__ == "__main__":
    main()
