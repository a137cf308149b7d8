#!/usr/bin/env python3
"""PyTorch baselines for benches/train_step.rs: the same CAC gradient step (authors' conv encoder, twin
critics, target copies, actor, two Adam optimisers) as a plain PyTorch loop, and d3rlpy's DiscreteSAC with the
same encoder. Prints gradient steps/s per batch size. Run with the threads the Rust bench uses:

    python benches/pytorch_baseline.py --threads 2 --steps 300
"""
import argparse
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


class Encoder(nn.Module):
    """Conv2d(5,20,3,p1) -> LeakyReLU(0.2) -> MaxPool(2,1) -> Conv2d(20,30,3) -> LeakyReLU -> MaxPool(2,1)
    -> Linear(30,64) -> LayerNorm -> LeakyReLU: the encoder of src/nn.rs."""

    def __init__(self, hidden=64):
        super().__init__()
        self.c1 = nn.Conv2d(5, 20, 3, padding=1)
        self.c2 = nn.Conv2d(20, 30, 3)
        self.fc = nn.Linear(30, hidden)
        self.norm = nn.LayerNorm(hidden)

    def forward(self, x):
        x = F.max_pool2d(F.leaky_relu(self.c1(x), 0.2), 2, 1)
        x = F.max_pool2d(F.leaky_relu(self.c2(x), 0.2), 2, 1)
        return F.leaky_relu(self.norm(self.fc(x.flatten(1))), 0.2)


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.enc = Encoder()
        self.head = nn.Linear(64, 10)

    def forward(self, x):
        return self.head(self.enc(x))


def plain_cac(batch, steps, states, data):
    feats, s_idx, acts, rews, s2_idx, done = data
    actor, q1, q2 = Net(), Net(), Net()
    q1t, q2t = Net(), Net()
    q1t.load_state_dict(q1.state_dict())
    q2t.load_state_dict(q2.state_dict())
    opt_a = torch.optim.Adam(actor.parameters(), lr=1e-4, eps=1e-4)
    opt_c = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=6.25e-5, eps=1e-4)
    zeta, gamma, beta = 1.0, 0.99, 0.1
    n = len(acts)

    def step(i):
        idx = torch.randint(0, n, (batch,))
        s = feats.index_select(0, s_idx[idx])
        s2 = feats.index_select(0, s2_idx[idx])
        a, r, d = acts[idx], rews[idx], done[idx]
        with torch.no_grad():
            logp2 = F.log_softmax(actor(s2), -1)
            qt = torch.minimum(q1t(s2), q2t(s2))
            y = r + gamma * (1 - d) * (logp2.exp() * (qt - zeta * logp2)).sum(-1)
        qa1, qa2 = q1(s), q2(s)
        loss = 0
        for q in (qa1, qa2):
            q_sa = q.gather(1, a[:, None]).squeeze(1)
            loss = loss + F.mse_loss(q_sa, y) + beta * (torch.logsumexp(q, -1) - q_sa).mean()
        opt_c.zero_grad()
        loss.backward()
        opt_c.step()
        qmin = torch.minimum(qa1, qa2).detach()
        logp = F.log_softmax(actor(s), -1)
        actor_loss = (logp.exp() * (zeta * logp - qmin)).sum(-1).mean()
        opt_a.zero_grad()
        actor_loss.backward()
        opt_a.step()
        if i % 8000 == 0:
            q1t.load_state_dict(q1.state_dict())
            q2t.load_state_dict(q2.state_dict())

    for i in range(20):
        step(i + 1)
    t = time.perf_counter()
    for i in range(steps):
        step(i + 1)
    return steps / (time.perf_counter() - t)


_ENCODER_FACTORY = None


def encoder_factory():
    """d3rlpy's factory for the conv encoder above, registered once per process."""
    global _ENCODER_FACTORY
    if _ENCODER_FACTORY is None:
        import dataclasses
        from d3rlpy.models.encoders import EncoderFactory, register_encoder_factory

        @dataclasses.dataclass()
        class CacEncoderFactory(EncoderFactory):
            def create(self, observation_shape):
                return Encoder()

            @staticmethod
            def get_type():
                return "cac_conv"

        register_encoder_factory(CacEncoderFactory)
        _ENCODER_FACTORY = CacEncoderFactory
    return _ENCODER_FACTORY()


def d3rlpy_sac(batch, steps, data):
    import d3rlpy
    feats, s_idx, acts, rews, s2_idx, done = data
    # One trajectory per 20 transitions; d3rlpy stores observations per transition.
    obs = feats.index_select(0, s_idx).numpy()
    terminals = np.zeros(len(acts), dtype=np.float32)
    terminals[19::20] = 1.0
    dataset = d3rlpy.dataset.MDPDataset(obs, acts.numpy(), rews.numpy(), terminals)
    sac = d3rlpy.algos.DiscreteSACConfig(
        batch_size=batch, actor_learning_rate=1e-4, critic_learning_rate=6.25e-5, gamma=0.99,
        actor_encoder_factory=encoder_factory(), critic_encoder_factory=encoder_factory(),
        target_update_interval=8000,
    ).create(device="cpu:0")
    kw = dict(show_progress=False, logger_adapter=d3rlpy.logging.NoopAdapterFactory(), save_interval=10**9)
    sac.fit(dataset, n_steps=20, n_steps_per_epoch=20, **kw)
    t = time.perf_counter()
    sac.fit(dataset, n_steps=steps, n_steps_per_epoch=steps, **kw)
    return steps / (time.perf_counter() - t)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--skip-d3rlpy", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(1)
    states, n = 20_000, 100_000
    data = (
        torch.rand(states, 5, 5, 5),
        torch.randint(0, states, (n,)),
        torch.randint(0, 10, (n,)),
        torch.rand(n),
        torch.randint(0, states, (n,)),
        (torch.rand(n) < 0.05).float(),
    )
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    for batch in (64, 256):
        print(f"pytorch-loop cac batch {batch}: {plain_cac(batch, args.steps, states, data):.1f} steps/s")
        if not args.skip_d3rlpy:
            print(f"d3rlpy DiscreteSAC batch {batch}: {d3rlpy_sac(batch, args.steps, data):.1f} steps/s")


if __name__ == "__main__":
    main()
