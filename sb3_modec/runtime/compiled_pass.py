"""
MoDeC's deployed batch-1 pass as numba-compiled functions (numpy, numba and scipy's BLAS only): the kernels of
:class:`sb3_modec.runtime.compiled.CompiledRuntime`.

Every function reads the export's weights file as it lies, one flat float32 array, through a *table* of
``(offset, rows, cols)`` entries (:func:`weight_table`): an entry is a 2-D view of the file, so nothing is copied at
load or at run time and a call takes a handful of arguments (numba's dispatch cost grows with their number). The
matrix products are ``np.dot`` on those views, which numba lowers to a direct BLAS ``sgemv`` / ``sgemm`` call
(scipy's BLAS): no per-operator dispatch between them, which is what the ONNX Runtime graphs pay at every node.

The numbers are those of :class:`sb3_modec.nets.SoftModularNet`'s sparse pass, laid out as
:func:`sb3_modec.nets.deployed_pass.deployed_plan` lays out a count pattern: only the selected modules run; a
layer reading one distinct source (one module, or the copies a bypassed layer passes on) takes ``ReLU(source)``
with no routing (its renormalised weight is exactly 1); routing weights over a subset of sources are a softmax over
their logits; a layer with no module passes its routed inputs on; and the routing network runs only as far as the
last mixing that needs it (head ``j`` needs the probabilities of heads ``0 .. j - 1``).
"""

from __future__ import annotations

import functools

import numba as nb
import numpy as np

#: ``dims`` entries (an int64 array handed to every kernel)
LAYERS, MODULES, WIDTH, ROUTING, OBSERVATION, TASKS, ACTIONS, SELECTOR_LAYERS, ITERATIVE_LAYERS, UNIT_BOUNDS = range(10)
NUM_DIMS = 10
#: Fixed entries of the weight table, then per routing head (weights, bias), per condition, per module, per selector
#: layer (pi_ms, then pi_ims)
ENC_W, ENC_B, TASK_W, RH_W, RH_B, MU_W, MU_B, LOW, HIGH = range(9)
FIXED_ENTRIES = 9


@nb.njit(cache=True)
def head_entry(head: int) -> int:
    """Table index of routing head ``head``'s weights (its bias: the next)."""
    return FIXED_ENTRIES + 2 * head


@nb.njit(cache=True)
def condition_entry(num_layers: int, head: int) -> int:
    """Table index of the condition of routing head ``head`` >= 1 (its bias: the next)."""
    return FIXED_ENTRIES + 2 * num_layers + 2 * (head - 1)


@nb.njit(cache=True)
def module_entry(num_layers: int, num_modules: int, layer: int, module: int) -> int:
    """Table index of module ``module`` of layer ``layer`` (its bias: the next)."""
    return FIXED_ENTRIES + 4 * num_layers - 2 + 2 * (layer * num_modules + module)


@nb.njit(cache=True)
def selector_entry(num_layers: int, num_modules: int, layer: int) -> int:
    """Table index of pi_ms's linear layer ``layer`` (its bias: the next); pi_ims's layers follow pi_ms's."""
    return module_entry(num_layers, num_modules, num_layers, 0) + 2 * layer


def table_entry(weights: dict[str, list], name: str, index: int | None = None) -> list[int]:
    """
    One ``(offset, rows, cols)`` entry (in float32 elements) of a weight table: the array ``name`` of the manifest's
    ``weights`` (name -> (byte offset, shape)), or with ``index`` the index-th slice of a stacked (M, ...) array. A
    bias or a bound vector is one row.
    """
    offset, shape = weights[name]
    offset, shape = int(offset) // 4, [int(d) for d in shape]
    if index is not None:
        shape = shape[1:]
        offset += index * int(np.prod(shape))
    return [offset, 1, shape[0]] if len(shape) == 1 else [offset, shape[0], shape[1]]


def weight_table(weights: dict[str, list], num_layers: int, num_modules: int, prefixes: tuple[str, ...]) -> np.ndarray:
    """
    The ``(offset, rows, cols)`` entries (in float32 elements) of the arrays the kernels read, in their order.

    :param weights: The manifest's ``weights``: name -> (byte offset, shape)
    :param num_layers: L
    :param num_modules: M
    :param prefixes: The MLP selectors in the file, in table order (``("sel",)`` or ``("sel", "ims")``)
    :return: (entries, 3) int64; a bias or a bound vector is one row, a module its (W, W) slice of the layer's weights
    """

    entry = functools.partial(table_entry, weights)
    rows = [entry(name) for name in ("enc.w", "enc.b", "task.w", "rh.w", "rh.b", "mu.w", "mu.b", "low", "high")]
    for head in range(num_layers):
        rows += [entry(f"head{head}.w"), entry(f"head{head}.b")]
    for head in range(1, num_layers):
        rows += [entry(f"cond{head}.w"), entry(f"cond{head}.b")]
    for layer in range(num_layers):
        for module in range(num_modules):
            rows += [entry(f"mod{layer}.w", module), entry(f"mod{layer}.b", module)]
    for prefix in prefixes:
        rows += mlp_entries(weights, prefix)
    return np.asarray(rows, dtype=np.int64)


def mlp_entries(weights: dict[str, list], prefix: str) -> list[list[int]]:
    """The table entries of an exported MLP's layers (``<prefix>0.w``, ``<prefix>0.b``, ``<prefix>1.w`` ...), in order."""
    rows, index = [], 0
    while f"{prefix}{index}.w" in weights:
        rows += [table_entry(weights, f"{prefix}{index}.w"), table_entry(weights, f"{prefix}{index}.b")]
        index += 1
    return rows


def scratch_size(dims: np.ndarray) -> int:
    """Float32 values of :func:`actor_pass`'s work space, for the ``dims`` entries."""
    layers, m, width, routing = (int(dims[index]) for index in (LAYERS, MODULES, WIDTH, ROUTING))
    inputs = int(dims[OBSERVATION] + dims[TASKS])
    return 3 * m * width + 2 * width + 3 * routing + (layers + max(layers - 1, 1)) * m * m + m + inputs


def selector_widest(table: np.ndarray, dims: np.ndarray) -> int:
    """The widest input or output of a selector layer (each half of the selectors' work space holds one)."""
    first = int(selector_entry(int(dims[LAYERS]), int(dims[MODULES]), 0))
    return max([int(table[index, 1:].max()) for index in range(first, table.shape[0])] + [1])


@nb.njit(cache=True)
def view(flat: np.ndarray, table: np.ndarray, index: int) -> np.ndarray:
    """Table entry ``index`` as a (rows, cols) view of the weights."""
    offset, rows, cols = table[index, 0], table[index, 1], table[index, 2]
    return flat[offset : offset + rows * cols].reshape(rows, cols)


@nb.njit(cache=True)
def row(buffer: np.ndarray, start: int, size: int) -> np.ndarray:
    """A (1, size) view of a flat buffer."""
    return buffer[start : start + size].reshape(1, size)


@nb.njit(cache=True)
def linear(flat: np.ndarray, table: np.ndarray, index: int, x: np.ndarray, out: np.ndarray, relu: bool) -> None:
    """``out = x @ W + b`` (then its ReLU) for a (1, in) row ``x``; W and b at table entries ``index``, ``index + 1``."""
    np.dot(x, view(flat, table, index), out)
    bias = view(flat, table, index + 1)
    for i in range(out.shape[1]):
        value = out[0, i] + bias[0, i]
        out[0, i] = max(value, 0.0) if relu else value


@nb.njit(cache=True)
def _softmax(values: np.ndarray) -> None:
    """In-place softmax of a 1-D array, shifted by its maximum (as torch's)."""
    top = values.max()
    total = np.float32(0.0)
    for i in range(values.shape[0]):
        values[i] = np.exp(values[i] - top)
        total += values[i]
    for i in range(values.shape[0]):
        values[i] /= total


@nb.njit(cache=True)
def _routing_head(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    head: int,
    hidden: np.ndarray,
    routing_input: np.ndarray,
    condition: np.ndarray,
    logits: np.ndarray,
    probs: np.ndarray,
) -> None:
    """
    Routing head ``head``: its logits into ``logits`` (flat, head-major, M x M per head, M for the last), and for a
    head before the last its softmax over each target's sources into ``probs`` (flat, head-major), which conditions
    the later heads: ``ReLU(cond_j(probs of heads 0 .. j - 1) * hidden)`` is head j's input.
    """
    layers, m, routing = dims[LAYERS], dims[MODULES], dims[ROUTING]
    m2 = m * m
    if head > 0:
        linear(flat, table, condition_entry(layers, head), row(probs, 0, head * m2), condition, False)
        for i in range(routing):
            routing_input[0, i] = max(condition[0, i] * hidden[0, i], 0.0)
    outputs = m if head == layers - 1 else m2
    linear(flat, table, head_entry(head), routing_input, row(logits, head * m2, outputs), False)
    if head < layers - 1:
        probs[head * m2 : (head + 1) * m2] = logits[head * m2 : (head + 1) * m2]
        for target in range(m):
            _softmax(probs[head * m2 + target * m : head * m2 + (target + 1) * m])


@nb.njit(cache=True)
def _mix(
    logits: np.ndarray,
    sources: np.ndarray,
    count: int,
    active: np.ndarray,
    targets: np.ndarray,
    rows: int,
    out: np.ndarray,
    weights: np.ndarray,
    width: int,
) -> None:
    """
    Routed inputs ``out[t] = ReLU(sum_s w_ts sources[s])`` (flat, W per row) for the target modules
    ``targets[:rows]``: ``w_t`` the softmax over the routing logits (row-major, M per target) of the active sources
    ``active[:count]``, the routing weights renormalised over the active sources.
    """
    m = weights.shape[0]
    for t in range(rows):
        base = targets[t] * m
        for s in range(count):
            weights[s] = logits[base + active[s]]
        _softmax(weights[:count])
        for i in range(width):
            value = np.float32(0.0)
            for s in range(count):
                value += weights[s] * sources[s * width + i]
            out[t * width + i] = max(value, 0.0)


@nb.njit(cache=True)
def _selected(mask: np.ndarray, layer: int, m: int, targets: np.ndarray) -> int:
    """Write the module indices of layer ``layer``'s selected modules into ``targets``; return how many there are."""
    selected = 0
    for j in range(m):
        if mask[layer * m + j]:
            targets[selected] = j
            selected += 1
    return selected


@nb.njit(cache=True)
def _routing_heads(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    done: int,
    needed: int,
    encoded: np.ndarray,
    task: np.ndarray,
    embedding: np.ndarray,
    hidden: np.ndarray,
    routing_input: np.ndarray,
    condition: np.ndarray,
    logits: np.ndarray,
    probs: np.ndarray,
) -> int:
    """Run routing heads ``done .. needed - 1`` (the first call also the routing input e = ReLU(f(s, task) * h(task))
    and the hidden layer); return ``needed``."""
    for head in range(done, needed):
        if head == 0:
            np.dot(task, view(flat, table, TASK_W), embedding)
            for i in range(embedding.shape[1]):
                embedding[0, i] = max(encoded[0, i] * embedding[0, i], 0.0)
            linear(flat, table, RH_W, embedding, hidden, False)
            for i in range(hidden.shape[1]):
                routing_input[0, i] = max(hidden[0, i], 0.0)
        _routing_head(flat, table, dims, head, hidden, routing_input, condition, logits, probs)
    return max(done, needed)


@nb.njit(cache=True)
def _action_head(flat: np.ndarray, table: np.ndarray, unit_bounds: int, latent: np.ndarray, action: np.ndarray) -> None:
    """tanh of the Gaussian's mean on the latent, unscaled into the env's bounds (SB3's ``unscale_action``) unless they
    are [-1, 1], and clipped to them against rounding."""
    linear(flat, table, MU_W, latent, action, False)
    bounded_action(flat, table, LOW, unit_bounds, action)


@nb.njit(cache=True)
def bounded_action(flat: np.ndarray, table: np.ndarray, bounds: int, unit_bounds: int, action: np.ndarray) -> None:
    """In place, the Gaussian's mean in ``action`` (1, actions) -> tanh, unscaled into the env's bounds (SB3's
    ``unscale_action``; the low bounds at table entry ``bounds``, the high ones at the next) unless they are [-1, 1],
    and clipped to them against rounding."""
    low, high = view(flat, table, bounds), view(flat, table, bounds + 1)
    for i in range(action.shape[1]):
        value = np.tanh(action[0, i])
        if not unit_bounds:
            half_range = (high[0, i] - low[0, i]) / np.float32(2.0)
            value = max(min(value * half_range + (low[0, i] + half_range), high[0, i]), low[0, i])
        action[0, i] = value


@nb.njit(cache=True)
def state_task_input(observation: np.ndarray, task: np.ndarray, inputs: np.ndarray) -> None:
    """Write ``concat(state, task)`` into the (1, observation + tasks) row ``inputs``."""
    states = observation.shape[1]
    inputs[0, :states] = observation[0]
    inputs[0, states:] = task[0]


@nb.njit(cache=True)
def actor_pass(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    observation: np.ndarray,
    task: np.ndarray,
    mask: np.ndarray,
    scratch: np.ndarray,
    action: np.ndarray,
) -> None:
    """
    The deterministic action of the soft-modular actor on one mask, in the env's bounds.

    :param flat: The weights file, float32
    :param table: :func:`weight_table`
    :param dims: The ``dims`` entries (:data:`LAYERS` ...)
    :param observation: (1, observation) state
    :param task: (1, tasks) task one-hot
    :param mask: (L * M,) bool, at least one module
    :param scratch: float32 work space of at least :func:`scratch_size` values
    :param action: (1, actions) output
    """
    layers, m, width, routing = dims[LAYERS], dims[MODULES], dims[WIDTH], dims[ROUTING]
    states, tasks = dims[OBSERVATION], dims[TASKS]
    m2 = m * m
    # work space: the sources, the modules' outputs and the routed inputs (M rows of W each, flat), then the rest
    sources, produced, routed = scratch[: m * width], scratch[m * width : 2 * m * width], scratch[2 * m * width :]
    offset = 3 * m * width
    encoded, embedding = row(scratch, offset, width), row(scratch, offset + width, width)
    offset += 2 * width
    hidden, routing_input = row(scratch, offset, routing), row(scratch, offset + routing, routing)
    condition = row(scratch, offset + 2 * routing, routing)
    offset += 3 * routing
    logits = scratch[offset : offset + layers * m2]
    offset += layers * m2
    probs = scratch[offset : offset + max(layers - 1, 1) * m2]
    offset += max(layers - 1, 1) * m2
    weights = scratch[offset : offset + m]
    state_task = row(scratch, offset + m, states + tasks)
    state_task_input(observation, task, state_task)

    linear(flat, table, ENC_W, state_task, encoded, False)  # f(s, task)
    for i in range(width):  # ReLU(f(s, task)): the single source of layer 0
        routed[i] = max(encoded[0, i], 0.0)
    heads = 0  # routing heads computed so far
    active = np.empty(m, np.int64)  # module indices of the previous layer's sources (their routing logits' columns)
    targets = np.empty(m, np.int64)
    count = 1  # distinct sources of the next mixing (1: one vector, or copies of one)
    for layer in range(layers + 1):  # the module layers, then the final mixing (layer L)
        selected = _selected(mask, layer, m, targets) if layer < layers else 0
        if layer > 0:
            if layer == layers or selected == 0:  # the final mixing's single target, or a bypassed layer's M
                for j in range(1 if layer == layers else m):
                    targets[j] = j
            rows = 1 if (layer == layers or count == 1) else (selected if selected > 0 else m)
            if count == 1:  # one source: its renormalised weight is exactly 1, no routing
                for i in range(width):
                    routed[i] = max(sources[i], 0.0)
            else:  # this mixing reads routing head layer - 1
                heads = _routing_heads(
                    flat, table, dims, heads, layer, encoded, task, embedding, hidden, routing_input, condition, logits, probs
                )
                _mix(logits[(layer - 1) * m2 :], sources, count, active, targets, rows, routed, weights, width)
        if layer == layers:
            break
        if selected == 0:  # bypassed layer: its slots pass their routed inputs on
            count = 1 if count == 1 else m
            sources[: count * width] = routed[: count * width]
            for j in range(count):
                active[j] = j
            continue
        for slot in range(selected):  # only the selected modules run
            source = 0 if count == 1 else slot
            entry = module_entry(layers, m, layer, targets[slot])
            linear(flat, table, entry, row(routed, source * width, width), row(produced, slot * width, width), False)
            active[slot] = targets[slot]
        sources[: selected * width] = produced[: selected * width]
        count = selected
    _action_head(flat, table, dims[UNIT_BOUNDS], row(routed, 0, width), action)


@nb.njit(cache=True)
def mlp(flat: np.ndarray, table: np.ndarray, first: int, num_layers: int, x: np.ndarray, scratch: np.ndarray) -> np.ndarray:
    """An exported MLP (ReLU between its layers) on the (1, in) row ``x``; returns its output, a view of ``scratch``."""
    half = scratch.shape[0] // 2
    for layer in range(num_layers):
        outputs = table[first + 2 * layer, 2]
        out = row(scratch, (layer % 2) * half, outputs)
        linear(flat, table, first + 2 * layer, x, out, layer < num_layers - 1)
        x = out
    return x


@nb.njit(cache=True)
def selector_input(observation: np.ndarray, task: np.ndarray, fraction: np.float32, inputs: np.ndarray) -> None:
    """Write ``(state, task, K / N)`` at the head of the (1, in) selector input row ``inputs``."""
    states, tasks = observation.shape[1], task.shape[1]
    inputs[0, :states] = observation[0]
    inputs[0, states : states + tasks] = task[0]
    inputs[0, states + tasks] = fraction


@nb.njit(cache=True)
def select_top_k(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    observation: np.ndarray,
    task: np.ndarray,
    k: int,
    inputs: np.ndarray,
    work: np.ndarray,
    mask: np.ndarray,
) -> None:
    """
    pi_ms's mask: its scores of the N modules on ``(state, task, K / N)``, the K best set in ``mask`` ((N,) bool).

    :param inputs: (1, observation + tasks + 1) float32 row, the selector's input
    :param work: float32 work space of ``2 * selector_widest`` values
    """
    layers, m = dims[LAYERS], dims[MODULES]
    n = layers * m
    selector_input(observation, task, np.float32(k) / np.float32(n), inputs)
    scores = mlp(flat, table, selector_entry(layers, m, 0), dims[SELECTOR_LAYERS], inputs, work)
    order = np.argsort(scores[0])
    mask[:] = False
    for i in range(n - k, n):
        mask[order[i]] = True


@nb.njit(cache=True)
def select_iterative(
    flat: np.ndarray,
    table: np.ndarray,
    dims: np.ndarray,
    observation: np.ndarray,
    task: np.ndarray,
    k: int,
    inputs: np.ndarray,
    work: np.ndarray,
    mask: np.ndarray,
) -> None:
    """
    pi_ims's greedy mask (eq. 5): K picks, each the most likely module not chosen yet given the picks so far.

    :param inputs: (1, observation + tasks + 1 + N) float32 row: ``(state, task, K / N, modules chosen so far)``
    :param work: float32 work space of ``2 * selector_widest`` values
    """
    layers, m = dims[LAYERS], dims[MODULES]
    n = layers * m
    selector_input(observation, task, np.float32(k) / np.float32(n), inputs)
    start = inputs.shape[1] - n
    inputs[0, start:] = 0.0
    first = selector_entry(layers, m, dims[SELECTOR_LAYERS])
    for _ in range(k):
        logits = mlp(flat, table, first, dims[ITERATIVE_LAYERS], inputs, work)
        best, pick = -np.inf, 0
        for j in range(n):
            if inputs[0, start + j] < 0.5 and logits[0, j] > best:
                best, pick = logits[0, j], j
        inputs[0, start + pick] = 1.0
    for j in range(n):
        mask[j] = inputs[0, start + j] > 0.5
