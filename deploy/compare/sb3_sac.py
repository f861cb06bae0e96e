"""Stable-Baselines3 SAC on Gymnasium HalfCheetah-v5: the peer of
`configs/half_cheetah_sac.toml` (method = "sac") in docs/performance.md.

Same network sizes (2 x 300 for the actor and each critic), batch 256, one
gradient step per env step, learning rate 3e-4, gamma 0.99, tau 0.005, the
entropy coefficient learned from 1.0, updates from step 256 (ours starts when
its buffer holds a batch), the same torch threads. Prints progress to stderr
and one JSON object (steps/s, every episode's return) to stdout.

    python deploy/compare/sb3_sac.py --steps 100000 --threads 2 --seed 0
"""
import argparse
import json
import sys
import time

import gymnasium as gym
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback


class Curve(BaseCallback):
    """Every finished episode's return, and a progress line every 10 s."""

    def __init__(self):
        super().__init__()
        self.returns, self.start, self.last = [], time.perf_counter(), time.perf_counter()

    def _on_step(self):
        for info in self.locals["infos"]:
            if "episode" in info:
                self.returns.append((self.num_timesteps, float(info["episode"]["r"])))
        now = time.perf_counter()
        if now - self.last >= 10:
            self.last = now
            recent = [r for _, r in self.returns[-5:]]
            print(f"[sb3] {self.num_timesteps} steps, {self.num_timesteps / (now - self.start):.1f} steps/s, "
                  f"last returns {recent}", file=sys.stderr, flush=True)
        return True


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--matmul", choices=["fp32", "bf16"], default="fp32",
                    help="float32 matmul precision on the CPU, as ours: bf16 = oneDNN takes the inputs in bfloat16")
    a = ap.parse_args()
    torch.set_flush_denormal(True)  # as ours (learner/src/cpu.rs)
    torch.set_num_threads(a.threads)
    torch.backends.mkldnn.matmul.fp32_precision = "bf16" if a.matmul == "bf16" else "ieee"
    env = gym.make("HalfCheetah-v5")
    model = SAC("MlpPolicy", env, learning_rate=3e-4, buffer_size=1_000_000, learning_starts=256, batch_size=256,
                tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, ent_coef="auto_1.0",
                policy_kwargs=dict(net_arch=[300, 300]), seed=a.seed, device="cpu", verbose=0)
    curve = Curve()
    start = time.perf_counter()
    model.learn(total_timesteps=a.steps, callback=curve)
    seconds = time.perf_counter() - start
    # Deterministic evaluation, 10 episodes, as ours.
    eval_env = gym.make("HalfCheetah-v5")
    evals = []
    for i in range(10):
        obs, _ = eval_env.reset(seed=1_000_003 + i)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = eval_env.step(action)
            total += float(r)
            done = term or trunc
        evals.append(total)
    print(json.dumps({"steps": a.steps, "seconds": seconds, "env_steps_per_second": a.steps / seconds, "threads": torch.get_num_threads(),
                      "matmul": a.matmul, "seed": a.seed, "returns": curve.returns, "eval_return": sum(evals) / len(evals), "eval_returns": evals,
                      "sb3": __import__("stable_baselines3").__version__, "torch": torch.__version__}))


if __name__ == "__main__":
    main()
