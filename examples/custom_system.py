"""Define a new control system from plain torch functions, then train SDEC-SAC on it.

The system: a cart on a rail with a spring to the origin and viscous friction, pushed by a
bounded force, with Gaussian noise on its velocity. The task: bring it to rest at the origin.
Nothing is subclassed: a ControlSystem is built from batched, differentiable torch functions and
validated once, when it is built.

    python examples/custom_system.py [--steps 6000] [--out runs/spring_cart]
"""

import argparse

import torch

from sdec_trl import ControlSystem, make_env
from sdec_trl.training import SACConfig, SACTrainer

DT = 0.05


def dynamics(state, action):
    """Noise-free semi-implicit Euler step of x'' = -k x - c x' + u."""
    pos, vel = state.unbind(-1)
    acc = -2.0 * pos - 0.3 * vel + action[..., 0]
    vel = vel + DT * acc
    return torch.stack([pos + DT * vel, vel], -1)


def reward(state, action):
    pos, vel = state.unbind(-1)
    return -(pos**2 + 0.1 * vel**2 + 0.01 * action[..., 0] ** 2)


def initial_state(batch_size, generator):
    u = torch.rand(batch_size, 2, generator=generator, device=generator.device)
    return (2.0 * u - 1.0) * torch.tensor([2.0, 1.0], device=generator.device)


spring_cart = ControlSystem(
    name="spring_cart",
    state_dim=2,
    action_dim=1,
    dynamics=dynamics,
    reward=reward,
    sample_initial_state=initial_state,
    action_low=[-1.0],
    action_high=[1.0],
    noise_std=[0.0, 0.5 * DT],
    horizon=100,
    dt=DT,
    gamma=0.99,
    observation_low=[-3.0, -3.0],
    observation_high=[3.0, 3.0],
    target_state=[0.0, 0.0],
    target_action=[0.0],
)

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=6_000)
    parser.add_argument("--out", default="runs/spring_cart")
    args = parser.parse_args()
    # the same batched TorchRL environment as the built-in systems
    print(make_env(spring_cart, num_envs=4, seed=0).rollout(3))
    config = SACConfig(
        system=spring_cart.name,
        features="nystrom",
        num_features=64,  # a 2-D state: 64 well-conditioned Mercer features cover it
        total_steps=args.steps,
        eval_every=2_000,
        warmup_steps=1_000,
    )
    trainer = SACTrainer(config, args.out, overwrite=True, system=spring_cart)
    summary = trainer.train()
    print(
        f"final evaluation return {summary['final_return_mean']:.2f} +- {summary['final_return_std']:.2f}"
    )
