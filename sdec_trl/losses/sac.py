r"""SDEC-SAC: soft actor-critic whose critic is linear in the spectral dynamics embedding.

This is the practical SDEC of the paper's "Simulations" section: SAC (Haarnoja et al. 2018)
with ``Q(s, a) = r(s, a) + gamma * (w^T psi(f(s, a)) + b)``. The objective is SAC v2, exactly as
TorchRL's :class:`~torchrl.objectives.SACLoss` states it, with a batch ``(s, a, r, s', d)``,
``a~ ~ pi(. | s)`` and ``a' ~ pi(. | s')`` reparameterised:

.. math::

    y &= r + \gamma (1 - d) \big(\min_j \bar Q_j(s', a') - \alpha \log \pi(a' | s')\big),\\
    L_Q &= \textstyle\sum_j \mathrm{mean}\, \ell(Q_j(s, a), y),\qquad
    L_\pi = \mathrm{mean}\big(\alpha \log \pi(a~ | s) - \min_j Q_j(s, a~)\big),\\
    L_\alpha &= \mathrm{mean}\big(-\log\alpha\, (\log \pi(a~ | s) + \bar H)\big),

with ``bar Q`` the target critic (Polyak-averaged, :class:`~torchrl.objectives.SoftUpdate`),
``d`` the ``terminated`` flag (time-limit truncations bootstrap) and ``bar H`` the target
entropy (``-action_dim`` by default). With n-step returns (Sutton 1988; TorchRL's
:class:`~torchrl.data.postprocs.MultiStep` on the collected data) the batch's ``r`` is the
discounted reward sum up to the bootstrap state ``s'``, ``k <= n`` steps ahead, written in
``steps_to_next_obs`` (the value estimator's key), and the target discounts by ``gamma ** k``.
The critic's own ``Q(s, a) = r(s, a) + ...`` is unchanged. With ``value_max`` (a bound the
rewards give: ``r <= r_max`` makes every discounted return ``<= r_max / (1 - gamma)``) the
bootstrapped ``min_j bar Q_j(s', a')`` is clipped at it before the entropy term: the Bellman
operator maps functions below the bound to functions below it, so the clip removes only
estimation error, and an upward drift of the critic cannot feed itself through the target.

What is reused and what differs. SACLoss provides the parameters (functional actor, the
``num_qvalue_nets`` critic copies and their targets), the temperature ``log_alpha`` and its
bounds, the target entropy, the keys (:meth:`set_keys`), the discount of the value estimator
(``make_value_estimator(gamma=...)``), the output format, the ``in_keys`` (SACLoss's, plus the
critic's input at ``s'``), and the ``td_error`` priority written into the batch. This class's
:meth:`forward` computes the same three losses from the same parameters without SACLoss's
tensordict copies, ``to_module`` swaps, distribution objects and ``vmap`` over the critic
copies: the target actor pass without a graph, the features of each batch once for all heads,
plain tensors throughout (what that saves: benchmarks/RESULTS.md). ``SACLoss.forward(loss, td)`` still works on this
object and gives the same numbers for the same random draws (the tests check it).
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import SACLoss
from torchrl.objectives.utils import distance_loss

from sdec_trl.checks import check_int, check_nonnegative, check_real
from sdec_trl.modules.actor import tanh_normal_parts, tanh_normal_rsample

__all__ = ["SpectralSACLoss", "centred_ridge_fit"]


def centred_ridge_fit(
    features: torch.Tensor,
    targets: torch.Tensor,
    ridge: float,
    anchor: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The ridge least-squares fit with an unpenalised bias, in float64.

    .. math::

        (w, b) = \arg\min_{w, b}\ \mathrm{mean}_i (\psi_i^\top w + b - z_i)^2
        + \lambda \|w - w_0\|^2,

    solved on the centred features: ``w = (C^T C / n + lambda I)^{-1} (C^T (z - z_bar) / n +
    lambda w_0)`` with ``C = psi - psi_bar``, ``b = z_bar - psi_bar^T w``. The anchor ``w_0``
    is zero (plain ridge) unless given: anchored at the weights it replaces, the fit keeps them
    in the directions the data does not determine (a proximal step) instead of shrinking them
    to zero. LSPE's regression step (Algorithm 1, eq.
    ``projected_least_square``); :meth:`SpectralSACLoss.fit_critic` uses it per head.

    Args:
        features (Tensor): ``psi``, shape ``[*H, n, k]`` (``H`` independent fits sharing the
            targets).
        targets (Tensor): ``z``, shape ``[n]``.
        ridge (float): ``lambda >= 0``.
        anchor (Tensor, optional): ``w_0``, broadcastable to ``[*H, k]`` (e.g. ``[N, k]``
            for ``N`` heads on one shared block ``[1, n, k]``). Defaults to zero.

    Returns:
        ``(w, b)`` in float64, shapes ``[*H, k]`` and ``[*H, 1]`` (the broadcast of the
        features' ``H`` with the anchor's).

    Examples:
        >>> import torch
        >>> psi = torch.randn(200, 3, dtype=torch.float64)
        >>> w, b = centred_ridge_fit(psi, psi @ torch.tensor([1.0, -2.0, 0.5]).double() + 3.0, 0.0)
        >>> torch.allclose(w, torch.tensor([1.0, -2.0, 0.5]).double()), round(float(b), 6)
        (True, 3.0)
    """
    check_nonnegative("ridge", ridge)
    f64 = torch.float64
    blocks, z = features.to(f64), targets.to(f64)
    n, k = blocks.shape[-2:]
    if z.shape != (n,):
        raise ValueError(
            f"targets must have shape [{n}] (one per feature row), got {tuple(z.shape)}."
        )
    mean_psi, mean_z = blocks.mean(-2, keepdim=True), z.mean()
    centred = blocks - mean_psi
    gram = centred.transpose(-1, -2) @ centred / n
    gram = gram + ridge * torch.eye(k, dtype=f64, device=gram.device)
    rhs = centred.transpose(-1, -2) @ (z - mean_z).unsqueeze(-1) / n  # [*H, k, 1]
    if anchor is not None:
        if anchor.shape[-1] != k:
            raise ValueError(
                f"anchor must end with the {k} features, got shape {tuple(anchor.shape)}."
            )
        rhs = rhs + ridge * anchor.to(f64).unsqueeze(-1)
    # Cholesky, not torch.linalg.solve: the matrix is symmetric positive (semi)definite, and
    # torch's batched LU on the CPU races for k above about 150 with more than one thread
    # (MKL's "Parameter 6 was incorrect on entry to DLASWP", then "Pivots given to lu_solve
    # must all be greater or equal to 1"; pytorch/pytorch#142815, open in torch 2.13): the
    # twin heads' fit ([2, n, 2048]) stopped every run on two threads
    chol, info = torch.linalg.cholesky_ex(gram)
    if bool((info == 0).all()):
        weight = torch.cholesky_solve(rhs, chol).squeeze(-1)  # [*H, k]
    else:  # singular (ridge 0 on rank-deficient features): the minimum-norm solution
        weight = torch.linalg.lstsq(gram, rhs, driver="gelsd").solution.squeeze(-1)
    bias = mean_z - (mean_psi.squeeze(-2) * weight).sum(-1, keepdim=True)  # [*H, 1]
    return weight, bias


class SpectralSACLoss(SACLoss):
    """SAC v2 with a critic ensemble: every head from one feature evaluation per batch of inputs.

    Args:
        actor_network (ProbabilisticActor): a tanh-Gaussian actor over ``(loc, scale)``
            (:func:`~sdec_trl.modules.make_actor`).
        qvalue_network (TensorDictModule): a :class:`~sdec_trl.modules.SpectralCritic` (or, for
            the baseline, a :class:`~sdec_trl.modules.MLPCritic`) wrapped with
            ``in_keys=[input_key, action_key]`` (``"state"`` for the spectral critic,
            ``"observation"`` for the MLP) and ``out_keys=["state_action_value"]``.

    Keyword Args:
        num_qvalue_nets (int, optional): heads of the clipped double-Q ensemble. Defaults to 2.
        loss_function (str, optional): ``"l2"``, ``"l1"`` or ``"smooth_l1"`` for the critic.
            Defaults to ``"l2"``.
        alpha_init (float, optional): initial temperature (the authors used 0.1).
        critic_ridge (float, optional): ``lambda >= 0``: ``L_Q`` gains ``lambda sum_j |w_j|^2``,
            the ridge of the LSPE objective (:class:`~sdec_trl.losses.LSPELoss`) on each head's
            weights ``w_j`` over the critic's (normalised, scaled) features, so the fixed
            point of the critic's fit is the ridge solution instead of the unregularised one.
            Spectral critics only. Defaults to 0.
        value_max (float, optional): an upper bound on the (hard) value, e.g.
            ``reward_scale * reward_max / (1 - gamma)``; the target critic's
            ``min_j bar Q_j(s', a')`` is clipped at it. ``None`` (the default) clips nothing.
        actor_horizon (int, optional): ``H >= 1``: the actor's loss runs the policy ``H - 1``
            steps through the model of the spectral critic's system (its dynamics, noise,
            reward and termination) before the critic (:meth:`_lookahead_actor_loss`); 1, the
            default, is SAC's. Needs a :class:`~sdec_trl.modules.SpectralCritic`, whose
            system's ``observe`` must give the actor's input.
        **kwargs: every other keyword of :class:`~torchrl.objectives.SACLoss`
            (``target_entropy``, ``fixed_alpha``, ``min_alpha``, ``max_alpha``, ...).

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.objectives import SoftUpdate
        >>> from sdec_trl import make_env
        >>> from sdec_trl.losses import SpectralSACLoss
        >>> from sdec_trl.modules import SpectralCritic, make_actor
        >>> from sdec_trl.transforms import RandomFourierFeatures
        >>> env = make_env("pendulum", num_envs=8, sigma=1.0, seed=0)
        >>> critic = TensorDictModule(
        ...     SpectralCritic(RandomFourierFeatures(env.system, 64, seed=0)),
        ...     in_keys=["state", "action"], out_keys=["state_action_value"])
        >>> loss = SpectralSACLoss(make_actor(env.system), critic, alpha_init=0.1)
        >>> loss.make_value_estimator(gamma=0.99)
        >>> target_updater = SoftUpdate(loss, tau=0.005)  # call .step() after each update
        >>> out = loss(env.rollout(4).reshape(-1))
        >>> sorted(k for k in out.keys() if k.startswith("loss"))
        ['loss_actor', 'loss_alpha', 'loss_qvalue']
    """

    def __init__(
        self,
        actor_network,
        qvalue_network: TensorDictModule,
        *,
        num_qvalue_nets: int = 2,
        loss_function: str = "l2",
        alpha_init: float = 0.1,
        critic_ridge: float = 0.0,
        value_max: float | None = None,
        actor_horizon: int = 1,
        **kwargs,
    ) -> None:
        critic = getattr(qvalue_network, "module", None)
        if not all(hasattr(critic, f) for f in ("values", "ensemble_forward")):
            raise ValueError(
                "qvalue_network must be a TensorDictModule wrapping a SpectralCritic or an "
                f"MLPCritic, got {type(critic if critic is not None else qvalue_network).__name__}; "
                "for another critic use torchrl.objectives.SACLoss."
            )
        if len(qvalue_network.in_keys) != 2 or len(qvalue_network.out_keys) != 1:
            raise ValueError(
                "qvalue_network must read [input_key, action_key] and write one value key, got "
                f"in_keys={qvalue_network.in_keys}, out_keys={qvalue_network.out_keys}."
            )
        check_int("num_qvalue_nets", num_qvalue_nets)
        if loss_function not in ("l2", "l1", "smooth_l1"):
            raise ValueError(
                f"loss_function must be 'l2', 'l1' or 'smooth_l1', got {loss_function!r}."
            )
        self.critic_ridge = check_nonnegative("critic_ridge", critic_ridge)
        if self.critic_ridge and not hasattr(critic, "_head_weights"):
            raise ValueError(
                "critic_ridge > 0 needs a SpectralCritic (a ridge on its linear heads), got "
                f"{type(critic).__name__}."
            )
        self.value_max = None if value_max is None else check_real("value_max", value_max)
        self.actor_horizon = check_int("actor_horizon", actor_horizon)
        if self.actor_horizon > 1 and not hasattr(getattr(critic, "features", None), "system"):
            raise ValueError(
                f"actor_horizon={actor_horizon} rolls the actor through the known model of a "
                f"SpectralCritic's system; {type(critic).__name__} has none: use actor_horizon=1."
            )
        # the model's noise for the look-ahead (None: a deterministic system), decided here so
        # a compiled update does not branch on a tensor
        noisy = self.actor_horizon > 1 and critic.features.system.is_noisy
        self.__dict__["_model_noise_std"] = critic.features.system.noise_std if noisy else None
        net, low, high = tanh_normal_parts(actor_network)
        super().__init__(
            actor_network,
            qvalue_network,
            num_qvalue_nets=num_qvalue_nets,
            loss_function=loss_function,
            alpha_init=alpha_init,
            **kwargs,
        )
        # The actor's own network, called directly: SACLoss keeps the actor's parameters
        # as they are (no copies) unless delay_actor, which SAC v2 does not use.
        if self.delay_actor:
            raise ValueError("delay_actor=True is not supported (SAC v2 has no target actor).")
        self.__dict__["_actor_net"] = net
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)

    def __deepcopy__(self, memo):
        # deepcopy copies actor_network_params (a TensorDictParams) apart from the parameters
        # of the actor's modules, which forward calls directly: link them again, or a copy
        # would train parameters its forward never reads
        new = self.__class__.__new__(self.__class__)
        memo[id(self)] = new
        new.__dict__.update(copy.deepcopy(self.__dict__, memo))
        new.actor_network_params.to_module(new.actor_network)
        return new

    # ------------------------------------------------------------------ critic ensemble
    def _make_vmap(self) -> None:
        super()._make_vmap()
        # SACLoss.forward calls ``self._vmap_qnetworkN0(td, stacked_params)``: evaluate the
        # heads together (one embedding), so SACLoss.forward stays usable on this object.
        self._vmap_qnetworkN0 = self._qvalue_ensemble

    def _qvalue_ensemble(
        self, tensordict: TensorDictBase, params: TensorDictBase
    ) -> TensorDictBase:
        in_key, action_key = self.qvalue_network.in_keys
        value = self.qvalue_network.module.ensemble_forward(
            tensordict.get(in_key), tensordict.get(action_key), params.get("module")
        )
        return TensorDict(
            {self.qvalue_network.out_keys[0]: value},
            batch_size=[value.shape[0], *tensordict.batch_size],
            device=tensordict.device,
        )

    # ------------------------------------------------------------------ the losses
    def _set_in_keys(self) -> None:
        # SACLoss's keys, plus the critic's input at the next step (this forward embeds
        # (s', a') through the critic's own input, e.g. the state, not the observation)
        super()._set_in_keys()
        in_key = self.qvalue_network.in_keys[0]
        self._in_keys = sorted(set(self._in_keys) | {in_key, ("next", in_key)}, key=str)

    @torch.no_grad()
    def soft_target(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The soft Bellman target ``y`` of the module docstring, ``[B]``, without a graph:
        ``a' ~ pi(. | s')`` drawn with ``torch.randn``, the target critic's minimum over the
        heads (clipped at ``value_max``), ``gamma ** k`` with n-step returns."""
        keys = self.tensor_keys
        if tensordict.ndim != 1:
            tensordict = tensordict.reshape(-1)
        batch = tensordict.batch_size[0]
        reward = tensordict.get(("next", keys.reward)).reshape(batch)
        terminated = tensordict.get(("next", keys.terminated)).reshape(batch)
        action = tensordict.get(keys.action)
        next_x = tensordict.get(("next", self.qvalue_network.in_keys[0]))
        loc, scale = self._actor_net(tensordict.get(("next", self.actor_network.in_keys[0])))
        noise_next = torch.randn(loc.shape, dtype=loc.dtype, device=loc.device)
        next_action, next_log_prob = tanh_normal_rsample(
            loc, scale, self.action_low, self.action_high, noise_next
        )
        next_q = self.qvalue_network.module.values(
            next_x,
            next_action.to(action.dtype),
            self.target_qvalue_network_params.get("module"),
        ).min(0)[0]
        if self.value_max is not None:
            next_q = next_q.clamp_max(self.value_max)
        next_value = next_q - self._alpha * next_log_prob
        gamma = self.value_estimator.gamma
        # n-step returns (TorchRL's MultiStep: the reward is the discounted sum up to the
        # bootstrap state, k steps ahead): gamma ** k, as TorchRL's TD0Estimator
        steps = tensordict.get(self.value_estimator.tensor_keys.steps_to_next_obs, None)
        if steps is not None:
            gamma = gamma ** steps.reshape(batch).to(reward.dtype)
        return reward + gamma * (~terminated).to(reward.dtype) * next_value

    @torch.no_grad()
    def fit_critic(
        self, tensordict: TensorDictBase, ridge: float, anchor: str = "zero"
    ) -> dict[str, float]:
        r"""Sets the critic's heads to the least-squares fit of the soft Bellman targets.

        LSPE's regression step (Algorithm 1, eq. ``projected_least_square``; the same ridge
        regression as :class:`~sdec_trl.losses.LSPELoss`) with SAC's soft target: with
        ``y_i`` from :meth:`soft_target` (the target critic ``w_t``), each head ``j`` becomes

        .. math::

            (w_j, b_j) = \arg\min_{w, b}\ \mathrm{mean}_i \big(\bar\psi_j(s_i, a_i)^\top w
            + b - (y_i - c\, r_i) / \gamma\big)^2 + \lambda \|w - w_{0,j}\|^2,

        (:func:`centred_ridge_fit`) in float64, the bias unpenalised, ``bar psi_j`` head ``j``'s (normalised, scaled)
        features. Shared features (``heads = 1``) give every head the same fit. Called on
        samples of the current policy's recent data, it evaluates that policy as Algorithm 1
        does, where an SGD fit over the whole replay buffer settles on the off-policy fixed
        point (benchmarks/RESULTS.md, issue 11, finding 20).

        Args:
            tensordict: samples with this loss's :attr:`in_keys`.
            ridge: ``lambda >= 0``.
            anchor: ``w_0``: ``"zero"`` (plain ridge), or ``"heads"``, each head's current
                weights (a proximal step: the directions the samples do not determine keep
                what the critic had instead of shrinking to zero, and twin heads stay apart).

        Returns:
            ``{"fit_residual_rms": ...}``: the root-mean-square of ``Q_j(s, a) - y`` after the
            fit, the worst head.
        """
        check_nonnegative("ridge", ridge)
        if anchor not in ("zero", "heads"):
            raise ValueError(f"anchor must be 'zero' or 'heads', got {anchor!r}.")
        critic = self.qvalue_network.module
        if not hasattr(critic, "set_head_weights"):
            raise ValueError(
                f"fit_critic needs a SpectralCritic (linear heads), got {type(critic).__name__}."
            )
        if tensordict.ndim != 1:
            tensordict = tensordict.reshape(-1)
        target = self.soft_target(tensordict)
        x, action = (
            tensordict.get(self.qvalue_network.in_keys[0]),
            tensordict.get(self.tensor_keys.action),
        )
        psi, scaled_reward = critic.embed(x, action)
        z = (target - scaled_reward) / critic.discount  # [n]
        n = psi.shape[0]
        params = self.qvalue_network_params.get("module")
        num_heads = params.get(("head", "weight")).shape[0]
        blocks = psi.reshape(n, critic.heads, -1).transpose(0, 1)  # [heads, n, k]
        w0 = critic._head_weights(params)[0] if anchor == "heads" else None  # [N, k]
        weight, bias = centred_ridge_fit(blocks, z, ridge, anchor=w0)
        if critic.heads == 1 and w0 is None:
            weight, bias = weight.expand(num_heads, -1), bias.expand(num_heads, -1)
        critic.set_head_weights(params, weight, bias)
        q = critic.head_values(psi, scaled_reward, params)  # the fitted heads on the same features
        return {"fit_residual_rms": float((q - target).pow(2).mean(-1).sqrt().max())}

    def _lookahead_actor_loss(
        self,
        state: torch.Tensor,
        action: torch.Tensor,
        log_prob: torch.Tensor,
        alpha: torch.Tensor,
    ) -> torch.Tensor:
        r"""``actor_horizon = H > 1``: the actor's per-sample loss through ``H - 1`` steps of
        the known model before the critic (the module docstring's ``L_pi`` for ``H = 1``).

        With ``s_0 = s``, ``a_t ~ pi(. | obs(s_t))`` reparameterised (``a_0`` the draw of
        ``H = 1``), ``s_{t+1} = f(s_t, a_t) + eps_t`` (``eps_t`` drawn from the system's noise)
        and ``m_t`` one until a step ends in failure (the system's termination, whose step
        earns its failure reward; a failed rollout stays at its last state), the loss is

        .. math::

            \textstyle\sum_{t=0}^{H-2} \gamma^t m_t \big(\alpha \log\pi(a_t | s_t)
            - c\, r(s_t, a_t)\big) + \gamma^{H-1} m_{H-1} \big(\alpha \log\pi(a_{H-1} |
            s_{H-1}) - \min_j Q_j(s_{H-1}, a_{H-1})\big),

        the soft ``Q(s, a_0)`` of the policy expanded ``H - 1`` steps (a stochastic value
        gradient in the sense of Heess et al. 2015; the SAC-SVG(H) of Amos et al. 2021),
        differentiated through ``f`` and ``r`` to every action. The critic then sets only the
        value ``H - 1`` steps ahead: near an unstable goal the first steps' rewards rank the
        actions, not the critic's slope there (benchmarks/RESULTS.md, issue 11, finding 37).
        """
        critic = self.qvalue_network.module
        system = critic.features.system
        gamma = critic.discount
        scale = critic.reward_scale
        noise_std = self._model_noise_std
        noisy = noise_std is not None
        if noisy:
            noise_std = noise_std.to(device=state.device, dtype=state.dtype)
        params = self._cached_detached_qvalue_params.get("module")
        total = torch.zeros_like(log_prob)
        alive = torch.ones(log_prob.shape, dtype=torch.bool, device=log_prob.device)
        discount = 1.0
        for _ in range(self.actor_horizon - 1):
            reward = system.reward(state, action)
            next_state = system.dynamics(state, action)
            if noisy:
                next_state = next_state + torch.randn_like(next_state) * noise_std
            reward, failed = system.failure_step(reward, next_state)
            term = discount * (alpha * log_prob - scale * reward)
            total = total + torch.where(alive, term, torch.zeros_like(term))
            alive = alive & ~failed
            # a failed rollout stays at its last state (its later terms count for nothing),
            # so the model is never run far outside the region it describes
            state = torch.where(alive.unsqueeze(-1), next_state, state)
            discount *= gamma
            loc, std = self._actor_net(system.observe(state))
            noise = torch.randn(loc.shape, dtype=loc.dtype, device=loc.device)
            action, log_prob = tanh_normal_rsample(
                loc, std, self.action_low, self.action_high, noise
            )
            action = action.to(state.dtype)
        q = critic.values(state, action, params).min(0)[0]
        term = discount * (alpha * log_prob - q)
        return total + torch.where(alive, term, torch.zeros_like(term))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        if tensordict.ndim != 1:
            tensordict = tensordict.reshape(-1)
        critic = self.qvalue_network.module
        obs = tensordict.get(self.actor_network.in_keys[0])
        x = tensordict.get(self.qvalue_network.in_keys[0])
        action = tensordict.get(keys.action)

        low, high = self.action_low, self.action_high
        alpha = self._alpha
        # soft Bellman target (the noise is drawn in SACLoss's order: s' first, then s)
        target = self.soft_target(tensordict)

        # critic loss on the logged actions (sum over heads, mean over the batch)
        params = self.qvalue_network_params.get("module")
        q = critic.values(x, action, params)
        loss_qvalue = distance_loss(q, target.expand_as(q), loss_function=self.loss_function)
        loss_qvalue = loss_qvalue.sum(0).mean()
        if self.critic_ridge:
            loss_qvalue = (
                loss_qvalue + self.critic_ridge * critic._head_weights(params)[0].pow(2).sum()
            )
        q_detached = q.detach()
        # the priority of each sample, as SACLoss writes it (the largest |TD error| over heads)
        tensordict.set(keys.priority, (q_detached - target).abs().max(0)[0])

        # actor loss: a~ ~ pi(. | s) reparameterised, through f and r to the action, with the
        # critic parameters detached
        loc, scale = self._actor_net(obs)
        noise = torch.randn(loc.shape, dtype=loc.dtype, device=loc.device)
        new_action, log_prob_pi = tanh_normal_rsample(loc, scale, low, high, noise)
        if self.actor_horizon > 1:
            loss_actor = self._lookahead_actor_loss(x, new_action, log_prob_pi, alpha).mean()
        else:
            q_pi = critic.values(
                x, new_action, self._cached_detached_qvalue_params.get("module")
            ).min(0)[0]
            loss_actor = (alpha * log_prob_pi - q_pi).mean()
        loss_alpha = self._alpha_loss(log_prob_pi.detach()).mean()
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_qvalue": loss_qvalue,
                "loss_alpha": loss_alpha,
                "alpha": alpha,
                "entropy": -log_prob_pi.detach().mean(),
                # what the critic sees (diagnostics, no gradient): its scale and its fit
                "q_mean": q_detached.mean(),
                "target_mean": target.mean(),
                "td_error_rms": (q_detached - target).pow(2).mean().sqrt(),
            },
            batch_size=[],
        )
