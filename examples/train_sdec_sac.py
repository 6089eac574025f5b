"""SDEC-SAC on the noisy pendulum, written out with TorchRL pieces, top to bottom.

This is what ``sdec-trl train`` does (minus checkpoints, logs and the progress bar), so you can
read it, change it, and plug in your own parts:

    ControlEnv --> Collector --> TensorDictReplayBuffer --> SpectralSACLoss --> Adam + SoftUpdate

The critic is linear in the spectral dynamics embedding of the known dynamics:
``Q(s, a) = r(s, a) + gamma * (w^T psi(f(s, a)) + b)``, with ``psi`` random Fourier features of
the noise-free next state (normalised by a LayerNorm with a learnable gain, times 10).

    python examples/train_sdec_sac.py [--steps 15000] [--sigma 1.0]
"""

import argparse

import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

from sdec_trl import make_env
from sdec_trl.evaluation import evaluate_policy
from sdec_trl.losses import SpectralSACLoss
from sdec_trl.modules import SpectralCritic, make_actor
from sdec_trl.transforms import RandomFourierFeatures

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--steps", type=int, default=15_000)
parser.add_argument("--sigma", type=float, default=1.0)
parser.add_argument("--num-features", type=int, default=512)
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
torch.manual_seed(args.seed)

# 1. The environment: 8 pendulums simulated as one batch, s' = f(s, a) + eps.
env = make_env("pendulum", num_envs=8, sigma=args.sigma, seed=args.seed)
system = env.system

# 2. The spectral critic: random Fourier features of obs(f(s, a)) and a linear head.
features = RandomFourierFeatures(system, args.num_features, bandwidth=1.0, seed=args.seed + 1)
critic = TensorDictModule(
    SpectralCritic(features, normalize=True, scale=10.0),
    in_keys=["state", "action"],
    out_keys=["state_action_value"],
)

# 3. The actor (tanh-Gaussian MLP) and the SAC objective with two critic heads.
actor = make_actor(system, hidden=(256, 256))
loss = SpectralSACLoss(actor, critic, num_qvalue_nets=2, alpha_init=0.1)
loss.make_value_estimator(gamma=system.gamma)
target_update = SoftUpdate(loss, tau=0.005)
optimizer = torch.optim.Adam(
    [  # the trainer's defaults: a slower actor keeps the linear critic's policy from oscillating
        {"params": list(loss.actor_network_params.values(True, True)), "lr": 1e-4},
        {"params": list(loss.qvalue_network_params.values(True, True)), "lr": 3e-4},
        {"params": [loss.log_alpha], "lr": 3e-4},
    ]
)

# 4. Data: a Collector (1000 uniformly random warm-up frames) and a replay buffer.
collector = Collector(
    env,
    actor,
    frames_per_batch=8 * 25,
    total_frames=args.steps,
    init_random_frames=1000,
    auto_register_policy_transforms=False,
)
buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1_000_000))

# 5. The loop: one gradient update per collected frame, an evaluation every 2500 frames.
frames = 0
for batch in collector:
    buffer.extend(batch.reshape(-1))
    frames += batch.numel()
    if frames > 1000:
        for _ in range(batch.numel()):
            out = loss(buffer.sample(256))
            total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
            optimizer.zero_grad()
            total.backward()
            optimizer.step()
            target_update.step()
    if frames % 2500 < batch.numel():
        # the protocol of the benchmark: 50 fixed-seed episodes, deterministic policy
        result = evaluate_policy(actor, system)
        print(f"{frames:6d} frames: return {result.mean:8.1f} +- {result.std:6.1f}", flush=True)
collector.shutdown()
