"""FusedUpdate: the same step as backward + torch.optim.Adam + SoftUpdate, eager and compiled."""

import copy

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.objectives import SoftUpdate

from sdec_trl import make_env
from sdec_trl.losses import SpectralSACLoss
from sdec_trl.modules import MLPCritic, SpectralCritic, make_actor
from sdec_trl.training.fused_update import FusedUpdate
from sdec_trl.transforms import RandomFourierFeatures

ENV = make_env("pendulum", num_envs=4, sigma=1.0, seed=0)
LOSSES = ["loss_actor", "loss_qvalue", "loss_alpha"]
LRS = (1e-3, 3e-3, 1e-2)  # large enough that a wrong update shows within a few steps


def batch():
    torch.manual_seed(1)
    data = ENV.rollout(16, break_when_any_done=False).reshape(-1)
    data["next", "terminated"][::7] = True
    return data


def setup(critic="rff", alpha=0.0, actor_horizon=1):
    """A SpectralSACLoss on random features (alpha: their Bochner scale) or an MLP critic."""
    system = ENV.system
    if critic == "rff":
        feats = RandomFourierFeatures(system, 32, alpha=alpha, seed=0)
        net = SpectralCritic(feats, normalize=True, scale=3.0)
        in_keys = ["state", "action"]
    else:
        net = MLPCritic(3, 1, hidden=(16, 16))
        in_keys = ["observation", "action"]
    module = TensorDictModule(net, in_keys=in_keys, out_keys=["state_action_value"])
    torch.manual_seed(2)
    loss = SpectralSACLoss(
        make_actor(system, hidden=(32, 32)), module, alpha_init=0.5, actor_horizon=actor_horizon
    )
    loss.make_value_estimator(gamma=0.97)
    return loss


def adam(loss):
    def trainable(params):
        return [p for p in params.values(True, True) if p.requires_grad]

    groups = [
        {"params": trainable(loss.actor_network_params), "lr": LRS[0]},
        {"params": trainable(loss.qvalue_network_params), "lr": LRS[1]},
        {"params": [loss.log_alpha], "lr": LRS[2]},
    ]
    return torch.optim.Adam(groups)


def parts(loss):
    return adam(loss), SoftUpdate(loss, tau=0.05)


def reference_step(loss, optimizer, updater, data):
    out = loss(data)
    optimizer.zero_grad(set_to_none=True)
    sum(out[k] for k in LOSSES).backward()
    optimizer.step()
    updater.step()
    return torch.stack([out[k].detach() for k in LOSSES])


def assert_same_state(a, b, rtol, atol):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        torch.testing.assert_close(sa[key], sb[key], rtol=rtol, atol=atol, msg=key)


def run_pair(critic, steps, compile, rtol, atol, alpha=0.0, actor_horizon=1):
    ref = setup(critic, alpha, actor_horizon)
    fused = copy.deepcopy(ref)
    ref_opt, ref_upd = parts(ref)
    opt, upd = parts(fused)
    step = FusedUpdate(fused, opt, LOSSES, target_updater=upd, compile=compile)
    data = batch()
    for i in range(steps):
        torch.manual_seed(100 + i)
        expected = reference_step(ref, ref_opt, ref_upd, data)
        torch.manual_seed(100 + i)
        got = step(data)
        torch.testing.assert_close(got, expected, rtol=rtol, atol=atol)
    # parameters and targets, Adam's moments and step counts
    assert_same_state(fused, ref, rtol, atol)
    for p_ref, p in zip(
        (p for g in ref_opt.param_groups for p in g["params"]),
        (p for g in opt.param_groups for p in g["params"]),
    ):
        for key in ("step", "exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(
                opt.state[p][key], ref_opt.state[p_ref][key], rtol=rtol, atol=atol
            )
    return ref, fused, (ref_opt, ref_upd), (opt, upd), step


@pytest.mark.parametrize("critic", ["rff", "mlp"])
def test_eager_step_equals_backward_adam_and_soft_update(critic):
    ref, _, *_ = run_pair(critic, steps=6, compile=False, rtol=1e-4, atol=1e-5)
    # the comparison has teeth: the parameters moved well beyond the tolerance
    fresh = setup(critic).state_dict()
    moved = max(float((v - fresh[k]).abs().max()) for k, v in ref.state_dict().items())
    assert moved > 1e-3


def compile_with(monkeypatch, backend):
    """Make ``torch.compile`` (as FusedUpdate calls it) use ``backend``."""
    original = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: original(fn, backend=backend, **kw))


# alpha > 0: the features' overflow check breaks the graph; the step must stay right. That is
# dynamo's and AOTAutograd's work, which aot_eager does in full; alpha = 0 checks inductor's code
# (compiling the graph-broken step's 16 graphs to C++ as well costs about 45 s on 2 cores)
@pytest.mark.parametrize(("alpha", "backend"), [(0.0, "inductor"), (0.3, "aot_eager")])
@pytest.mark.filterwarnings("ignore:The .grad attribute of a Tensor that is not a leaf")
def test_compiled_step_equals_backward_adam_and_soft_update(alpha, backend, monkeypatch):
    compile_with(monkeypatch, backend)
    # inductor draws its own random numbers unless told to use eager's generator
    with torch._inductor.config.patch(fallback_random=True):
        _, _, _, _, step = run_pair("rff", 4, True, rtol=1e-4, atol=1e-5, alpha=alpha)
    assert step.compiled


def test_compiled_step_with_an_actor_horizon_is_one_graph_equal_to_the_eager_step(monkeypatch):
    # actor_horizon = 3 on the noisy pendulum: the look-ahead loop (model, noise, actor) traces
    # into the one graph (no fallback) and gives the reference step's numbers
    compile_with(monkeypatch, "aot_eager")
    _, _, _, _, step = run_pair("rff", 3, True, rtol=1e-4, atol=1e-5, actor_horizon=3)
    assert step.compiled


@pytest.mark.filterwarnings("ignore:.*recompile_limit")
def test_each_instance_compiles_its_own_graph_past_dynamos_recompile_limit(monkeypatch):
    # runs one after another in one process (a sweep, a benchmark worker): with one shared
    # code object, instances past dynamo's recompile limit ran eagerly without a word
    from torch._dynamo.utils import counters

    compile_with(monkeypatch, "eager")  # the limit is dynamo's: no backend code is needed

    data = batch()
    graphs = []
    with torch._dynamo.config.patch(recompile_limit=1):
        for _ in range(3):
            loss = setup()
            opt, upd = parts(loss)
            step = FusedUpdate(loss, opt, LOSSES, target_updater=upd)
            before = counters["stats"]["unique_graphs"]
            step(data)
            graphs.append(counters["stats"]["unique_graphs"] - before)
    assert all(n >= 1 for n in graphs), graphs  # every instance compiled, none fell back


def test_torch_adam_takes_over_from_the_state_it_leaves():
    """FusedUpdate's optimizer state is torch.optim.Adam's: it round-trips through
    state_dict and optimizer.step() continues the same run."""
    ref, fused, (ref_opt, ref_upd), (opt, upd), _ = run_pair(
        "rff", steps=3, compile=False, rtol=1e-4, atol=1e-5
    )
    resumed = adam(fused)  # (a new SoftUpdate would reset the targets)
    resumed.load_state_dict(opt.state_dict())
    data = batch()
    for i in range(3):
        torch.manual_seed(200 + i)
        expected = reference_step(ref, ref_opt, ref_upd, data)
        torch.manual_seed(200 + i)
        got = reference_step(fused, resumed, upd, data)
        torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
    assert_same_state(fused, ref, 1e-4, 1e-5)


def test_update_target_false_leaves_the_targets():
    loss = setup()
    opt, upd = parts(loss)
    step = FusedUpdate(loss, opt, LOSSES, target_updater=upd, compile=False)
    before = loss.target_qvalue_network_params.clone()
    step(batch(), update_target=False)
    assert (loss.target_qvalue_network_params == before).all()
    step(batch())
    assert not (loss.target_qvalue_network_params == before).all()


def test_bad_input():
    loss = setup()
    params = [loss.log_alpha]
    with pytest.raises(ValueError, match=r"torch\.optim\.Adam"):
        FusedUpdate(loss, torch.optim.SGD(params, lr=0.1), LOSSES, compile=False)
    with pytest.raises(ValueError, match="amsgrad"):
        FusedUpdate(loss, torch.optim.Adam(params, amsgrad=True), LOSSES, compile=False)
    with pytest.raises(ValueError, match="weight_decay"):
        FusedUpdate(loss, torch.optim.Adam(params, weight_decay=0.1), LOSSES, compile=False)
    with pytest.raises(ValueError, match="loss_keys"):
        FusedUpdate(loss, torch.optim.Adam(params), [], compile=False)
    with pytest.raises(ValueError, match="target_updater"):
        FusedUpdate(loss, torch.optim.Adam(params), LOSSES, target_updater=object())
    frozen = torch.nn.Parameter(torch.zeros(2), requires_grad=False)
    with pytest.raises(ValueError, match="requires a gradient"):
        FusedUpdate(loss, torch.optim.Adam([frozen]), LOSSES, compile=False)
