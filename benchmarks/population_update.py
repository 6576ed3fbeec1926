"""The population's update three ways, CPU time per member (the design of agents.population).

    MUJOCO_GL=disable python benchmarks/population_update.py [--sizes 1,5,15] [--reps 20]

For N members with the same shapes, one forward and backward pass of a SMERL-shaped loss (policy
sample through the twin critics with detached weights, the critics' TD-shaped loss, the
discriminator's cross-entropy) is timed

- ``loop``: N separate agents, one after the other (what N processes or N standalone agents do);
- ``vmap``: ``torch.func.vmap`` over ``functional_call`` of the one-agent modules on stacked
  parameters (agents.population's design: the loss stays written once, for one agent);
- ``stacked``: the same loss written by hand for stacked weights (``baddbmm`` over an
  ``[N, in, out]`` weight per layer, the critics as a 2N-member ensemble): the design not
  adopted, for comparison.

at the benchmark's 2x256 nets with batch 256 (cheetah-sized) and nav2d's paper 2x32 with batch
128. Observation 18, action 6, K = 5 latents (cheetah_goal's shapes). Nothing is asserted.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch.func import functional_call, vmap  # noqa: E402

from smerl_dmc.networks import Discriminator, EnsembleMLP, TanhGaussianPolicy  # noqa: E402

D, K, A = 18, 5, 6


class Nets(torch.nn.Module):
    def __init__(self, hidden):
        super().__init__()
        self.pi = TanhGaussianPolicy(D + K, A, hidden)
        self.q = EnsembleMLP(2, D + K + A, hidden, 1)
        self.d = Discriminator(D, K, hidden)

    def forward(self, obs, act, z, noise):
        oz = torch.cat([obs, F.one_hot(z, K).float()], 1)
        a, logp = self.pi.sample(oz, noise)
        q_pi = self.q(torch.cat([oz, a], 1), detach_params=True)
        q = self.q(torch.cat([oz, act], 1))
        return ((logp - q_pi.min(0).values.squeeze(-1)).mean() + q.square().mean()
                + F.cross_entropy(self.d(obs), z))


def _ensemble(members, fan_in, hidden, out):
    dims, ws, bs = [fan_in, *hidden, out], [], []
    for a, b in zip(dims[:-1], dims[1:], strict=True):
        ws.append(((torch.rand(members, a, b) * 2 - 1) / math.sqrt(a)).requires_grad_())
        bs.append(torch.zeros(members, 1, b, requires_grad=True))
    return ws, bs


def _forward(ws, bs, x, detach=False):
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        if detach:
            w, b = w.detach(), b.detach()
        x = torch.baddbmm(b, x, w)
        if i < len(ws) - 1:
            x = F.relu(x)
    return x


def _timed(fn, reps):
    for _ in range(3):
        fn()
    t = time.process_time()
    for _ in range(reps):
        fn()
    return (time.process_time() - t) / reps


def measure(n: int, hidden: tuple[int, ...], batch: int, reps: int) -> dict:
    obs, act = torch.randn(n, batch, D), torch.rand(n, batch, A) * 2 - 1
    z, noise = torch.randint(K, (n, batch)), torch.randn(n, batch, A)
    nets = [Nets(hidden) for _ in range(n)]

    def loop():
        for i, m in enumerate(nets):
            m.zero_grad()
            m(obs[i], act[i], z[i], noise[i]).backward()

    params = {k: torch.stack([dict(m.named_parameters())[k].detach() for m in nets])
              .requires_grad_() for k, _ in nets[0].named_parameters()}
    batched = vmap(lambda p, *args: functional_call(nets[0], p, args))

    def vmapped():
        for p in params.values():
            p.grad = None
        batched(params, obs, act, z, noise).sum().backward()

    pi, q, d = (_ensemble(n, D + K, hidden, 2 * A), _ensemble(2 * n, D + K + A, hidden, 1),
                _ensemble(n, D, hidden, K))

    def stacked():
        oz = torch.cat([obs, F.one_hot(z, K).float()], 2)
        mean, log_std = _forward(*pi, oz).split(A, -1)
        log_std = log_std.clamp(-20, 2)
        u = mean + log_std.exp() * noise
        a = torch.tanh(u)
        logp = ((-0.5 * noise.square() - log_std).sum(-1)
                - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1))
        q_pi = _forward(*q, torch.cat([oz, a], 2).repeat_interleave(2, 0), True).view(n, 2, -1)
        qq = _forward(*q, torch.cat([oz, act], 2).repeat_interleave(2, 0)).view(n, 2, -1)
        logits = _forward(*d, obs)
        ((logp - q_pi.min(1).values).mean() + qq.square().mean()
         + F.cross_entropy(logits.reshape(-1, K), z.reshape(-1))).backward()

    return {name: _timed(fn, reps) / n * 1e3
            for name, fn in (("loop", loop), ("vmap", vmapped), ("stacked", stacked))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="1,5,15")
    parser.add_argument("--reps", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    load = os.getloadavg()
    print(f"torch {torch.__version__}, load average {load[0]:.2f}; ms of CPU per member per "
          "update (forward + backward)")
    print(f"{'nets':<14} {'N':>3} {'loop':>8} {'vmap':>8} {'stacked':>8}")
    for hidden, batch in (((256, 256), 256), ((32, 32), 128)):
        for n in (int(x) for x in args.sizes.split(",")):
            r = measure(n, hidden, batch, args.reps)
            print(f"{'x'.join(map(str, hidden)) + f', B{batch}':<14} {n:>3} {r['loop']:>8.2f} "
                  f"{r['vmap']:>8.2f} {r['stacked']:>8.2f}")


if __name__ == "__main__":
    main()
