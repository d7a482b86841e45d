from itertools import pairwise

import pytest
import torch as th

from sb3_modec.nets import SoftModularNet
from sb3_modec.nets.masks import random_mask, top_k_mask

OBS_DIM, NUM_TASKS, BATCH = 6, 3, 5


def make_net(**kwargs) -> SoftModularNet:
    th.manual_seed(0)
    return SoftModularNet(OBS_DIM, NUM_TASKS, **kwargs).double()


def make_inputs(batch: int = BATCH) -> tuple[th.Tensor, th.Tensor]:
    generator = th.Generator().manual_seed(1)
    obs = th.randn(batch, OBS_DIM, generator=generator, dtype=th.float64)
    task = th.eye(NUM_TASKS, dtype=th.float64)[th.randint(0, NUM_TASKS, (batch,), generator=generator)]
    return obs, task


def renormalised_mix(probs: th.Tensor, sources: th.Tensor, active: th.Tensor) -> th.Tensor:
    """The mixing as its definition reads: routing probabilities renormalised over the active sources, p a / sum(p a)."""
    weights = probs * active.unsqueeze(-2)
    return th.bmm(weights / weights.sum(-1, keepdim=True), sources)


def mask_with(net: SoftModularNet, modules: list[int]) -> th.Tensor:
    mask = th.zeros(net.total_modules, dtype=th.float64)
    mask[modules] = 1.0
    return mask


@pytest.mark.parametrize("layers,modules", [(4, 4), (2, 8), (8, 2), (1, 3)])
def test_shapes(layers, modules):
    net = make_net(num_layers=layers, num_modules=modules, module_width=16, output_dim=7)
    obs, task = make_inputs()
    assert net(obs, task).shape == (BATCH, 7)
    assert net(obs, task, mask_with(net, [0])).shape == (BATCH, 7)
    assert net.total_modules == layers * modules


@pytest.mark.parametrize("k", [1, 2, 4, 7, 16])
def test_sparse_path_equals_dense_path(k):
    net = make_net(module_width=32)
    obs, task = make_inputs()
    generator = th.Generator().manual_seed(k)
    for _ in range(5):
        mask = random_mask(th.tensor([k]), net.total_modules, generator).double()[0]
        sparse = net(obs, task, mask)
        dense = net(obs, task, mask.expand(BATCH, -1))
        assert th.allclose(sparse, dense, atol=1e-5)
        assert th.allclose(sparse.float(), dense.float(), atol=1e-5)


def test_per_sample_masks_match_single_masks():
    net = make_net(module_width=16)
    obs, task = make_inputs()
    masks = random_mask(th.arange(1, BATCH + 1), net.total_modules, th.Generator().manual_seed(0)).double()
    dense = net(obs, task, masks)
    for row in range(BATCH):
        assert th.allclose(dense[row], net(obs[row : row + 1], task[row : row + 1], masks[row])[0], atol=1e-8)


def test_per_sample_pass_gradients_match_single_mask_passes():
    """The per-sample path (each module on the rows that select it) has the gradients of batch-1 sparse passes."""
    th.manual_seed(0)
    net = SoftModularNet(OBS_DIM, NUM_TASKS, module_width=16)  # float32, as in training
    obs, task = (tensor.float() for tensor in make_inputs(8))
    masks = random_mask(th.tensor([1, 2, 3, 5, 8, 12, 15, 16]), net.total_modules, th.Generator().manual_seed(3))
    masks[1] = mask_with(net, [4, 13]).float()  # layers 0 and 2 bypassed in this row
    net.zero_grad()
    net(obs, task, masks).square().sum().backward()
    batched = {name: parameter.grad.clone() for name, parameter in net.named_parameters()}
    net.zero_grad()
    for row in range(8):
        net(obs[row : row + 1], task[row : row + 1], masks[row]).square().sum().backward()
    for name, parameter in net.named_parameters():
        assert th.allclose(batched[name], parameter.grad, atol=1e-5), name


def test_a_mask_with_a_gradient_gets_the_dense_pass_gradient():
    """Straight-through masks (pi_ms's RL term): an inactive module's mask entry sees that module's output."""
    net = make_net(module_width=16)
    obs, task = make_inputs(4)
    hard = random_mask(th.tensor([2, 5, 9, 16]), net.total_modules, th.Generator().manual_seed(1)).double()
    hard[0, :4] = 0.0  # a bypassed first layer
    mask = hard.clone().requires_grad_(True)
    net(obs, task, mask).square().sum().backward()
    reference_mask = hard.clone().requires_grad_(True)
    stream, probs, final_weights, _, _ = net.routing(obs, task)
    layer_mask = reference_mask.view(4, net.num_layers, net.num_modules)
    sources, active = stream.unsqueeze(1).expand(-1, net.num_modules, -1), th.ones(4, net.num_modules, dtype=th.float64)
    for layer in range(net.num_layers):  # every module on every row, the mask only in the routing
        inputs = sources if layer == 0 else th.relu(renormalised_mix(probs[layer - 1], sources, active))
        active = layer_mask[:, layer]
        bypass = (active.sum(-1) == 0).view(-1, 1)
        sources = th.where(bypass.unsqueeze(-1), inputs, net._run_modules(layer, None, inputs))
        active = th.where(bypass, th.ones_like(active), active)
    th.relu(renormalised_mix(final_weights.unsqueeze(1), sources, active).squeeze(1)).square().sum().backward()
    assert th.allclose(mask.grad, reference_mask.grad, atol=1e-10)
    assert bool((mask.grad[hard == 0] != 0).any())


def test_state_index_runs_several_masks_per_state():
    net = make_net(module_width=16)
    obs, task = make_inputs(3)
    index = th.tensor([0, 0, 2, 1, 2, 2])
    masks = random_mask(th.tensor([1, 4, 9, 16, 2, 7]), net.total_modules, th.Generator().manual_seed(0)).double()
    assert th.allclose(net(obs, task, masks, state_index=index), net(obs[index], task[index], masks), atol=1e-10)
    with pytest.raises(ValueError, match="state_index"):
        net(obs, task, masks[0], state_index=index)


def test_mask_changes_output_and_full_mask_is_default():
    net = make_net(module_width=16)
    obs, task = make_inputs()
    assert th.equal(net(obs, task), net(obs, task, net.full_mask().double()))
    assert not th.allclose(net(obs, task), net(obs, task, mask_with(net, [0, 5, 10])))


def test_inactive_modules_get_exactly_zero_gradient():
    net = make_net(module_width=16)
    obs, task = make_inputs()
    active = [1, 4, 6, 13]
    for mask in (mask_with(net, active), mask_with(net, active).expand(BATCH, -1)):
        net.zero_grad()
        net(obs, task, mask).pow(2).sum().backward()
        # a layer the sparse pass never touched has no gradient at all: zero
        weight_grad = th.cat([th.zeros_like(w) if w.grad is None else w.grad for w in net.module_weights]).flatten(1)
        bias_grad = th.cat([th.zeros_like(b) if b.grad is None else b.grad for b in net.module_biases])
        for module in range(net.total_modules):
            if module in active:
                assert weight_grad[module].abs().sum() > 0
            else:
                assert th.all(weight_grad[module] == 0) and th.all(bias_grad[module] == 0)


def test_routing_rows_sum_to_one_over_active_sources():
    net = make_net(module_width=16)
    obs, task = make_inputs()
    _, probs, final_weights, logits, _ = net.routing(obs, task)
    assert len(probs) == net.num_layers - 1
    for prob in probs:
        assert th.allclose(prob.sum(-1), th.ones(BATCH, net.num_modules, dtype=th.float64))
    assert th.allclose(final_weights.sum(-1), th.ones(BATCH, dtype=th.float64))
    source_active = th.tensor([1.0, 0.0, 1.0, 0.0], dtype=th.float64)
    identity = th.eye(net.num_modules, dtype=th.float64).expand(BATCH, -1, -1)
    for active in (source_active, source_active.clone().requires_grad_(True)):  # masked softmax, product form
        mixed = SoftModularNet._mix(logits[0], identity, active)
        assert th.allclose(mixed.sum(-1), th.ones(BATCH, net.num_modules, dtype=th.float64))  # renormalised rows
        assert th.all(mixed[..., [1, 3]] == 0)  # no weight on inactive sources
        assert th.allclose(mixed, renormalised_mix(probs[0], identity, source_active), atol=1e-12)


@pytest.mark.parametrize("gap", [60.0, 100.0, 200.0])
def test_peaked_routing_renormalises_without_underflow(gap):
    """Trained routing grows peaked. A mask of sources whose routing probabilities are below float32's range must
    still renormalise over them: outputs and gradients finite and equal to the float64 computation of the
    definition (p a / sum(p a)). In probability space float32 gave NaN gradients from a logit gap of 100 and NaN
    outputs at 200 (a joint phase ended in NaN)."""
    th.manual_seed(0)
    net = SoftModularNet(OBS_DIM, NUM_TASKS, module_width=16, routing_width=16)
    with th.no_grad():  # every target's routing strongly prefers source 0; the masks below never select a source 0
        for head in net.routing_heads:
            head.bias.copy_(gap * (th.arange(head.bias.numel()) % net.num_modules == 0).float())
    obs, task = (tensor.float() for tensor in make_inputs(4))
    single = mask_with(net, [1, 6, 11, 14]).float()
    per_sample = th.stack([single, mask_with(net, [2, 7, 9, 15]).float(), single, mask_with(net, [3, 5, 10, 13]).float()])
    for mask in (single, per_sample, per_sample.clone().requires_grad_(True)):
        net.float().zero_grad()
        output = net(obs, task, mask)
        output.square().sum().backward()
        gradients = [parameter.grad for parameter in net.parameters() if parameter.grad is not None]
        assert th.isfinite(output).all() and all(th.isfinite(gradient).all() for gradient in gradients)
        stream, probs, final_weights, _, _ = net.double().routing(obs.double(), task.double())  # the reference
        rows = mask.detach().double().expand(4, -1).view(4, net.num_layers, net.num_modules)
        sources, active = stream, th.ones(4, net.num_modules, dtype=th.float64)
        for layer in range(net.num_layers):
            inputs = sources.unsqueeze(1).expand(-1, net.num_modules, -1) if layer == 0 else sources
            if layer > 0:
                inputs = th.relu(renormalised_mix(probs[layer - 1], sources, active))
            sources = net._run_modules(layer, None, inputs) * rows[:, layer].unsqueeze(-1)
            active = rows[:, layer]
        expected = th.relu(renormalised_mix(final_weights.unsqueeze(1), sources, active).squeeze(1))
        assert th.allclose(output.double(), expected, rtol=1e-4, atol=1e-5)


def test_empty_first_layer_forwards_the_encoding():
    """A layer with no active module is bypassed: with only layer 1's modules, layer 0 forwards ReLU(f(s))."""
    net = make_net(num_layers=2, num_modules=2, module_width=8)
    obs, task = make_inputs()
    stream = net.routing(obs, task).stream
    out = net(obs, task, mask_with(net, [3]))  # only module 1 of layer 1
    expected = th.relu(th.relu(stream) @ net.module_weights[1][1] + net.module_biases[1][1])
    assert th.allclose(out, expected)


def test_flops_monotone_in_k_and_modules_dominate():
    net = SoftModularNet(39, 10)
    n = net.total_modules
    flops = []
    for k in range(1, n + 1):
        flops.append(net.flops(top_k_mask(th.rand(1, n), th.tensor([k]))[0]))
    assert all(later > earlier for earlier, later in pairwise(flops))
    assert flops[-1] == net.flops()
    assert flops[n // 4 - 1] <= 0.4 * flops[-1]


def test_flops_count_matches_a_hand_count():
    net = SoftModularNet(2, 1, num_layers=1, num_modules=2, module_width=4, routing_width=3)
    # f(s, task) (2 + 1)*4 + h 1*4 + routing hidden 4*3 + final head 3*2 + modules 2*4*4 + final mix 2*4
    assert net.flops() == 12 + 4 + 12 + 6 + 32 + 8
    # one module: its output is the only source, the final weight is exactly 1, no routing runs: f(s, task) + the module
    assert net.flops(th.tensor([1.0, 0.0])) == 12 + 16


@pytest.mark.parametrize(
    "mask,message",
    [(th.ones(5), "shape"), (th.full((16,), 0.5), "0 or 1"), (th.zeros(16), "no module")],
)
def test_bad_masks_raise(mask, message):
    net = make_net(module_width=8)
    obs, task = make_inputs()
    with pytest.raises(ValueError, match=message):
        net(obs, task, mask.double())


def test_top_k_mask_has_exactly_k_ones():
    k = th.tensor([1, 3, 16, 8])
    masks = top_k_mask(th.randn(4, 16), k)
    assert th.equal(masks.sum(-1).long(), k)


@pytest.mark.parametrize("modules", [[5], [0, 4, 8, 12], [3, 6]])
def test_masks_without_routing_still_read_the_task(modules):
    # one module, or one per layer: every routing weight is 1 whatever the task, so only f(s, task) can carry it
    net = make_net(module_width=16)
    obs = make_inputs(1)[0].expand(NUM_TASKS, -1)
    task = th.eye(NUM_TASKS, dtype=th.float64)
    with th.no_grad():
        outputs = net(obs, task, mask_with(net, modules))
    for other in outputs[1:]:
        assert not th.allclose(outputs[0], other, rtol=0.0, atol=1e-6)
