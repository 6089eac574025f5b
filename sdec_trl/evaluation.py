"""The evaluation protocol, written once for every controller (docs/systems.md).

50 episodes from fixed seeds, the deterministic policy (the mean action), the undiscounted
episode return at reward scale 1 (no training-time reward scaling, no optional training-time
termination), and the mean and standard deviation of the return over those episodes. The 50
episodes run as one batch of a :class:`~sdec_trl.envs.ControlEnv`; an episode's return stops
accumulating at its first ``done`` (the cart-pole's track limit).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from sdec_trl.checks import check_int
from sdec_trl.envs import ControlEnv
from sdec_trl.errors import NonFiniteError
from sdec_trl.systems import ControlSystem

__all__ = ["EVAL_EPISODES", "EVAL_SEED", "EvaluationResult", "evaluate_policy"]

#: Number of evaluation episodes of the protocol.
EVAL_EPISODES = 50
#: Seed of the evaluation environment: every evaluation sees the same 50 starts and noise.
EVAL_SEED = 20_231_124


@dataclass
class EvaluationResult:
    """Returns of an evaluation and their summary.

    Attributes:
        returns: the undiscounted return of each episode.
        mean: mean return over the episodes.
        std: standard deviation of the return over the episodes (population, ``ddof = 0``).
        seconds: wall-clock time of the whole evaluation (the episodes run as one batch).
        num_episodes: number of episodes.
        episode_length: mean number of steps per episode.
    """

    returns: list[float] = field(repr=False)
    mean: float
    std: float
    seconds: float
    num_episodes: int
    episode_length: float

    @property
    def seconds_per_episode(self) -> float:
        """Wall-clock seconds per episode (the batch time divided by the episode count)."""
        return self.seconds / max(self.num_episodes, 1)

    def as_dict(self) -> dict:
        out = asdict(self)
        out.pop("returns")
        out["seconds_per_episode"] = self.seconds_per_episode
        return out


def evaluate_policy(
    policy: Callable[[TensorDictBase], TensorDictBase],
    system: ControlSystem,
    *,
    num_episodes: int = EVAL_EPISODES,
    seed: int = EVAL_SEED,
    device: torch.device | str | None = None,
    max_steps: int | None = None,
) -> EvaluationResult:
    """Runs the evaluation protocol of docs/systems.md for ``policy`` on ``system``.

    Args:
        policy: a TensorDict module (or callable) reading the env's keys (``observation``,
            ``state``) and writing ``action``; run under ``ExplorationType.DETERMINISTIC``.
        system: the system to evaluate on; build it without training-time options (reward
            scaling, optional termination), e.g. ``make_system(name, sigma)``.
        num_episodes: number of episodes (50 in the protocol).
        seed: seed of the evaluation env (fixed: the same starts and noise every time).
        device: where to simulate; defaults to CPU.
        max_steps: episode length; defaults to the system's horizon.

    Returns:
        An :class:`EvaluationResult`.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from sdec_trl import make_system
        >>> from sdec_trl.evaluation import evaluate_policy
        >>> zero = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 1),
        ...                         in_keys=["observation"], out_keys=["action"])
        >>> result = evaluate_policy(zero, make_system("pendulum"), num_episodes=10)
        >>> result.num_episodes, result.mean < -500
        (10, True)
    """
    check_int("num_episodes", num_episodes)
    steps = system.horizon if max_steps is None else check_int("max_steps", max_steps)
    env = ControlEnv(system, num_envs=num_episodes, device=device, seed=seed)
    t0 = time.perf_counter()
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(steps, policy, break_when_any_done=False, auto_reset=True)
    except NonFiniteError as err:
        raise NonFiniteError(str(err), function=err.function, phase="evaluation") from None
    seconds = time.perf_counter() - t0
    reward = rollout.get(("next", "reward"))[..., 0].to(torch.float64)
    done = rollout.get(("next", "done"))[..., 0]
    # an episode is alive at step t if no done happened strictly before t
    before = torch.cumsum(done.to(torch.int64), dim=1) - done.to(torch.int64)
    alive = before == 0
    returns = (reward * alive).sum(1)
    if not bool(torch.isfinite(returns).all()):
        raise NonFiniteError(
            "the evaluation returns are not finite; check the policy's actions.",
            function="policy",
            phase="evaluation",
        )
    mean = float(returns.mean())
    std = float(returns.std(unbiased=False)) if num_episodes > 1 else 0.0
    return EvaluationResult(
        returns=returns.tolist(),
        mean=mean,
        std=std if math.isfinite(std) else 0.0,
        seconds=seconds,
        num_episodes=num_episodes,
        episode_length=float(alive.sum(1).to(torch.float64).mean()),
    )
