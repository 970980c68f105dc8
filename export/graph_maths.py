"""The rotation and kinematics maths of a one-graph file, written for few, wide ONNX ops.

The numpy reference is ``bpg.runtime.rotations`` and ``bpg.runtime.kinematics`` (the one
implementation, which the runtime and the training use). These functions compute the same
values in a form that becomes few graph nodes: constant products instead of element
arithmetic, one product for a cross product, Shepperd's method without divisions, FK by
pointer doubling. They are written against the tiny array namespace of
``bpg.runtime.posegraph`` (``ops``), so the exporter runs them on graph values
(``bpg.export.onnx_ops``) and the tests run them on numpy against the reference
(``tests/test_posegraph.py``: to 1e-12 in float64, and as a float32 graph).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from bpg.runtime.posegraph import ROLL_A, ROLL_B, ROLL_D, cross
from bpg.runtime.reach import FRAME_JOINTS, QMUL_A, QMUL_B, reach_hands
from bpg.runtime.reach import MODE as REACH_MODE
from bpg.runtime.skeleton import HEAD_JOINT, NUM_JOINTS, PARENTS


def _cross_with(e: np.ndarray) -> np.ndarray:
    """(3, 3): ``a @ M == cross(a, e)`` for a constant vector e."""
    return np.stack([np.cross(row, e) for row in np.eye(3)])


#: (3, 6): b1 @ ALT = [b1 x ex | b1 x ey] (the fallbacks of a degenerate 6D pair)
ALT = np.concatenate([_cross_with(np.array([1.0, 0, 0])), _cross_with(np.array([0, 1.0, 0]))],
                     1)


def _quat_forms() -> np.ndarray:
    """(16, 9) constant: the 9 entries of R(q), row-major, as quadratic forms of a unit q,
    ``R = (q q^T).ravel() @ Q`` (w^2 + x^2 - y^2 - z^2 = 1 - 2 (y^2 + z^2) etc.)."""
    quad = np.zeros((4, 4, 9))
    w, x, y, z = range(4)

    def put(k, terms):
        for c, i, j in terms:
            quad[i, j, k] += c

    put(0, [(1, w, w), (1, x, x), (-1, y, y), (-1, z, z)])
    put(1, [(2, x, y), (-2, w, z)])
    put(2, [(2, x, z), (2, w, y)])
    put(3, [(2, x, y), (2, w, z)])
    put(4, [(1, w, w), (-1, x, x), (1, y, y), (-1, z, z)])
    put(5, [(2, y, z), (-2, w, x)])
    put(6, [(2, x, z), (-2, w, y)])
    put(7, [(2, y, z), (2, w, x)])
    put(8, [(1, w, w), (-1, x, x), (-1, y, y), (1, z, z)])
    return quad.reshape(16, 9)


QUAT_FORMS = _quat_forms()
#: (4, 16) twice: (q @ PAIR_I) * (q @ PAIR_J) = (q q^T).ravel() (no broadcasting products;
#: the selections of the reach's quaternion product)
PAIR_I, PAIR_J = QMUL_A, QMUL_B
#: (16, 10): the nine entries of R(q) and |q|^2 from (q q^T).ravel()
QUAT_FORMS_NORM = np.concatenate([QUAT_FORMS, np.eye(4).reshape(16, 1)], 1)


def quat_to_matrix(ops: Any, q):
    """(..., 4) (w, x, y, z) -> (..., 3, 3) as rotations.quat_to_matrix (normalised first),
    written as quadratic forms: all nine entries and |q|^2 in one product."""
    shape = tuple(q.shape[:-1])
    pairs = (q @ ops.const(PAIR_I, q)) * (q @ ops.const(PAIR_J, q))
    r9, norm2 = ops.split(pairs @ ops.const(QUAT_FORMS_NORM, q), [9, 1], -1)
    return ops.reshape(r9 / ops.clamp_min(norm2, 1e-30), shape + (3, 3))


#: (3, 7): b1 @ ALT_X = [b1 x ex | b1 x ey | b1_x] (the fallbacks of a degenerate 6D pair and
#: the coordinate that picks one, in one product)
ALT_X = np.concatenate([ALT, np.eye(3)[:, 0:1]], 1)
#: (3, 3) of ones: ``(a * b) @ DOT_SPREAD`` is the dot product a . b in every column
DOT_SPREAD = np.ones((3, 3))


def _gram_schmidt(ops: Any, d6):
    """(..., 6) -> b1, b2 (..., 3): the first two columns of R by Gram-Schmidt, with the
    fallbacks of rotations.sixd_to_matrix for a degenerate pair. Each normalisation is one
    ``ops.normalize`` (a single LpNormalization in the graph; its result is only used where
    the norm exceeds eps, so it equals the reference's ``x / max(|x|, eps)``), each norm test
    compares the squared norm with eps^2, the dot product is a constant product."""
    eps = ops.eps(d6)
    a1, a2 = ops.split(d6, [3, 3], -1)
    b1 = ops.where(ops.sum_sq_last(a1) > eps * eps, ops.normalize(a1),
                   ops.const([1.0, 0.0, 0.0], d6))
    a2 = a2 - ((b1 * a2) @ ops.const(DOT_SPREAD, d6)) * b1
    alt_x, alt_y, b1_x = ops.split(b1 @ ops.const(ALT_X, d6), [3, 3, 1], -1)
    alt = ops.normalize(ops.where(ops.abs(b1_x) < 0.9, alt_x, alt_y))
    b2 = ops.where(ops.sum_sq_last(a2) > eps * eps, ops.normalize(a2), alt)
    return b1, b2


def sixd_to_rows(ops: Any, d6):
    """(..., 6) -> (..., 9): the rows of R^T (b1, b2, b3: the columns of R) by Gram-Schmidt;
    a degenerate pair gives a valid rotation, as rotations.sixd_to_matrix."""
    b1, b2 = _gram_schmidt(ops, d6)
    return ops.cat([b1, b2, cross(ops, b1, b2)], -1)


def _frame_lift() -> np.ndarray:
    """(13, 10): a frame ``[b1 | b2 | the six terms of b1 x b2 | 1]`` -> ``[rows of R^T | 1]``
    (b3 = the terms @ ROLL_D)."""
    lift = np.zeros((13, 10))
    lift[0:6, 0:6] = np.eye(6)
    lift[6:12, 6:9] = ROLL_D
    lift[12, 9] = 1.0
    return lift


FRAME_LIFT = _frame_lift()
#: the identity rotation as a frame
FRAME_IDENTITY = np.concatenate([[1.0, 0, 0, 0, 1, 0],
                                 (np.array([1.0, 0, 0]) @ ROLL_A) * (np.array([0, 1.0, 0])
                                                                     @ ROLL_B), [1.0]])


#: (6, 2): the squared norms of the two halves of ``[a1 | a2] * [a1 | a2]``
HALF_NORMS = np.kron(np.eye(2), np.ones((3, 1)))
#: The fast decode is taken where every squared norm exceeds this many eps^2: a margin
#: over the fallbacks' own test, so the two tests' roundings cannot disagree
FAST_MARGIN = 4.0


def _frame(ops: Any, d6, b1, b2):
    ones = ops.const(np.ones((1,) + tuple(d6.shape[1:-1]) + (1,)), d6)
    ones = ops.broadcast_to(ones, tuple(d6.shape[:-1]) + (1,))
    return ops.cat([b1, b2, (b1 @ ops.const(ROLL_A, d6)) * (b2 @ ops.const(ROLL_B, d6)), ones],
                   -1)


def sixd_to_frame(ops: Any, d6):
    """(B, N, 6) -> (B, N, 13): ``[b1 | b2 | (b1 @ ROLL_A) * (b2 @ ROLL_B) | 1]``, the rotation
    in a form whose every consumer is one product: the rows of R^T are ``frame @
    FRAME_LIFT[:, :9]`` (the cross product's constant sum and the constant column that
    carries biases are folded into the consumers' constants).

    Gram-Schmidt without its fallbacks (no selections) unless some pair of the batch is
    degenerate (or not finite): then, through ``ops.cond`` (one If node in the graph), the
    decode with the fallbacks of rotations.sixd_to_matrix. Where no pair is degenerate the
    two are the same numbers (each fallback selection picks the normalised vector)."""
    eps = ops.eps(d6)
    a1, a2 = ops.split(d6, [3, 3], -1)
    b1 = ops.normalize(a1)
    a2 = a2 - ((b1 * a2) @ ops.const(DOT_SPREAD, d6)) * b1
    halves = ops.cat([a1, a2], -1)
    norms = (halves * halves) @ ops.const(HALF_NORMS, d6)         # (B, N, 2) squared
    degenerate = ops.any_false(norms > FAST_MARGIN * eps * eps)    # NaN compares false
    return ops.cond(degenerate, lambda o: _frame(o, d6, *_gram_schmidt(o, d6)),
                    _frame(ops, d6, b1, ops.normalize(a2)))


def sixd_to_matrix(ops: Any, d6):
    """(..., 6) -> (..., 3, 3), as rotations.sixd_to_matrix."""
    return ops.t(ops.reshape(sixd_to_rows(ops, d6), tuple(d6.shape[:-1]) + (3, 3)))


def _shepperd_map() -> tuple[np.ndarray, np.ndarray]:
    """(9, 20) and (20,): from the rows of R^T (9,) to Shepperd's four candidate quaternions
    each scaled by its own 2 sqrt(radicand) (then they are linear in R: candidate w is
    (1 + tr, m21 - m12, m02 - m20, m10 - m01), ...), and the four candidate keys
    (tr, m00, m11, m22) whose first largest picks one (rotations.matrix_to_quat)."""
    def m(i, j):  # R[i, j] is entry 3 j + i of the rows of R^T
        v = np.zeros(9)
        v[3 * j + i] = 1.0
        return v

    d = [m(2, 1) - m(1, 2), m(0, 2) - m(2, 0), m(1, 0) - m(0, 1),
         m(0, 1) + m(1, 0), m(0, 2) + m(2, 0), m(1, 2) + m(2, 1)]
    rad = [m(0, 0) + m(1, 1) + m(2, 2), m(0, 0) - m(1, 1) - m(2, 2),
           -m(0, 0) + m(1, 1) - m(2, 2), -m(0, 0) - m(1, 1) + m(2, 2)]
    cands = [[rad[0], d[0], d[1], d[2]], [d[0], rad[1], d[3], d[4]],
             [d[1], d[3], rad[2], d[5]], [d[2], d[4], d[5], rad[3]]]
    cols, bias = [], []
    for k, cand in enumerate(cands):
        for c, v in enumerate(cand):
            cols.append(v)
            bias.append(1.0 if c == k else 0.0)  # the radicands are 1 + ...
    keys = [rad[0], m(0, 0), m(1, 1), m(2, 2)]
    cols += keys
    bias += [0.0] * 4
    return np.stack(cols, 1), np.asarray(bias)


SHEPPERD, SHEPPERD_BIAS = _shepperd_map()
#: (10, 16): from ``[rows of R^T | 1]`` to the candidates (the bias as the last row); (10, 4):
#: to the keys (two products: cheaper in onnxruntime than one product and a Split)
SHEPPERD_CAND = np.concatenate([SHEPPERD[:, :16], SHEPPERD_BIAS[None, :16]], 0)
SHEPPERD_KEYS = np.concatenate([SHEPPERD[:, 16:], np.zeros((1, 4))], 0)
#: (16, 4): sums candidate k's four entries into the quaternion
PICK_SUM = np.tile(np.eye(4), (4, 1))
#: (10, 10): ``[rows | 1]`` from ``[rows | 0]`` plus the constant 1 (rows_to_quat's lift)
ROWS_LIFT = np.eye(10)


def _shepperd(ops: Any, x, lift: np.ndarray):
    """Shepperd's method on a rotation ``x`` whose ``x @ lift`` is ``[rows of R^T | 1]``."""
    cand = x @ ops.const(lift @ SHEPPERD_CAND, x)
    keys = x @ ops.const(lift @ SHEPPERD_KEYS, x)
    picked = (cand * ops.as_float(ops.first_max_mask(keys, 4), x)) @ ops.const(PICK_SUM, x)
    # w >= 0: the sign factor sign(sign(w) + 1/2) is -1 for w < 0 and 1 for w >= 0 (-0.0
    # included), as the reference's flip where w < 0
    flip = ops.sign(ops.sign(picked[..., 0:1]) + 0.5)
    return ops.normalize(picked) * flip


def rows_to_quat(ops: Any, rows):
    """(..., 9) rows of R^T -> (..., 4) unit (w, x, y, z), w >= 0: Shepperd's method with the
    first largest candidate, as rotations.matrix_to_quat, in two products, a selection (a
    product with the 0/1 mask), one normalisation (the picked candidate has norm
    4 |q_k| >= 2 for a rotation, so ``ops.normalize`` equals the reference's division by
    ``max(|q|, eps)``) and a sign factor."""
    ones = ops.broadcast_to(ops.const(np.ones((1,) * len(rows.shape)), rows),
                            tuple(rows.shape[:-1]) + (1,))
    return _shepperd(ops, ops.cat([rows, ones], -1), ROWS_LIFT)


def matrix_to_quat(ops: Any, mat):
    """(..., 3, 3) -> (..., 4), as rotations.matrix_to_quat."""
    return rows_to_quat(ops, ops.reshape(ops.t(mat), tuple(mat.shape[:-2]) + (9,)))


def _ancestors() -> np.ndarray:
    """(22, 22) 0/1: ANC[j, a] = 1 when joint a is j or one of its ancestors."""
    anc = np.zeros((NUM_JOINTS, NUM_JOINTS))
    for j in range(NUM_JOINTS):
        a = j
        while a >= 0:
            anc[j, a] = 1.0
            a = PARENTS[a]
    return anc


ANCESTORS = _ancestors()


def _path_len(j: int) -> int:
    n = 1
    while j != 0:
        j, n = PARENTS[j], n + 1
    return n


def _doubling_steps() -> list[list[int]]:
    """Ancestor indices of FK by pointer doubling over 23 slots (22 joints + an identity
    slot 22 above the root): step k maps slot j to its 2^k-th ancestor (22 past the root)."""
    up = [PARENTS[j] if j > 0 else NUM_JOINTS for j in range(NUM_JOINTS)] + [NUM_JOINTS]
    depth = max(_path_len(j) for j in range(NUM_JOINTS))
    steps = []
    while (1 << len(steps)) < depth:
        steps.append(up)
        up = [up[u] for u in up]
    return steps


DOUBLING = _doubling_steps()
#: the slot above each joint: its parent, the identity slot for the root
PARENT_SLOTS = [NUM_JOINTS] + list(PARENTS[1:])


def _product_maps() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(9, 27) twice and (27, 9): for 3x3 matrices flattened row-major,
    ``(a @ PA) * (b @ PB) @ S`` is ``a @ b`` (term (i, k, m) = a[i, m] b[m, k])."""
    pa, pb, sm = np.zeros((9, 27)), np.zeros((9, 27)), np.zeros((27, 9))
    for i in range(3):
        for k in range(3):
            for m in range(3):
                t = (3 * i + k) * 3 + m
                pa[3 * i + m, t] = pb[3 * m + k, t] = sm[t, 3 * i + k] = 1.0
    return pa, pb, sm


PROD_A, PROD_B, PROD_SUM = _product_maps()
#: (3, 9) and (9, 3): ``((v @ SPREAD) * m) @ GATHER_ROWS`` is ``v @ m`` for a flat 3x3 m
SPREAD = np.repeat(np.eye(3), 3, axis=1)
GATHER_ROWS = np.tile(np.eye(3), (3, 1))


#: (27, 27) twice: the next round's selections of the product terms (each round's constant
#: sum folded into them), and (27, 3): the terms of a global rotation times a spread offset
#: summed into the bone vector; (3, 27): an offset spread over the terms
TERMS_A, TERMS_B = PROD_SUM @ PROD_A, PROD_SUM @ PROD_B
TERMS_BONE = PROD_SUM @ GATHER_ROWS
SPREAD_TERMS = SPREAD @ PROD_SUM.T


def global_terms(ops: Any, rows, lift: np.ndarray | None = None,
                 identity: np.ndarray | None = None):
    """Local rotations as flattened rows of R^T (B, 22, 9) (or in a layout ``x`` whose
    ``x @ lift`` are the rows, ``identity`` the identity in it: a frame of
    :func:`sixd_to_frame`) -> the 27 product terms of each
    global rotation (B, 23, 27), an identity slot appended; ``@ PROD_SUM`` gives the global
    rotations' rows. By pointer doubling, ``G_j <- G_a(j) G_j`` with a(j) the 2^k-th ancestor
    (transposed: ``G_j^T <- G_j^T G_a(j)^T``; 3 rounds for SMPL's depth 8), each 3x3 product
    as two constant selections and one Mul (2-D products, where a batch of 23 3x3 products is
    23 small GEMM calls); the sum of each round's terms is folded into the next round's
    selections (TERMS_A, TERMS_B), so a round is two products, a Gather and a Mul."""
    lift = np.eye(9) if lift is None else lift
    identity = np.eye(3).ravel() if identity is None else identity
    eye = ops.broadcast_to(ops.const(identity.reshape(1, 1, -1), rows),
                           tuple(rows.shape[:1]) + (1, len(identity)))
    g = ops.cat([rows, eye], 1)
    sel_a, sel_b = ops.const(lift @ PROD_A, rows), ops.const(lift @ PROD_B, rows)
    terms = None
    for up in DOUBLING:
        terms = (g @ sel_a) * (ops.take(g, up, 1) @ sel_b)
        g, sel_a, sel_b = terms, ops.const(TERMS_A, rows), ops.const(TERMS_B, rows)
    return terms


def global_rows_flat(ops: Any, rows):
    """Local rotations as flattened rows of R^T (B, 22, 9) -> global rotations, same layout,
    with an identity slot appended (B, 23, 9) (:func:`global_terms` summed)."""
    return global_terms(ops, rows) @ ops.const(PROD_SUM, rows)


def bones_from_terms(ops: Any, terms, offsets):
    """Every bone vector in the world, ``G_parent(j) @ offsets[j]`` (B, 22, 3), from the
    product terms of the global rotations (B, 23, 27) (:func:`global_terms`), the root's
    offset turned by the identity slot: joint positions are ``ANCESTORS @ bones``. Each
    offset is spread over the terms of its entry (``x_e * sum(t) = sum(x_e * t)``), so the
    terms are summed once, together with the matrix-vector product."""
    t_par = ops.take(terms, PARENT_SLOTS, 1)                   # (B, 22, 27)
    return ((offsets @ ops.const(SPREAD_TERMS, offsets)) * t_par) @ ops.const(TERMS_BONE,
                                                                              offsets)


def forward_kinematics(ops: Any, local_rot, offsets):
    """Local rotations (B, 22, 3, 3), rest offsets (22, 3) -> global rotations (B, 22, 3, 3)
    and positions (B, 22, 3), as kinematics.forward_kinematics."""
    batch = tuple(local_rot.shape[:1])
    terms = global_terms(ops, ops.reshape(ops.t(local_rot), batch + (NUM_JOINTS, 9)))
    g = terms @ ops.const(PROD_SUM, local_rot)
    pos = ops.const(ANCESTORS, offsets) @ bones_from_terms(ops, terms, offsets)
    return ops.t(ops.reshape(g[:, 0:NUM_JOINTS], batch + (NUM_JOINTS, 3, 3))), pos


def _pinned_map() -> np.ndarray:
    """(23, 22): rows 0..21 = ANCESTORS - ANCESTORS[head] (joints relative to the head
    joint), row 22 = -ANCESTORS[head] (the root translation before adding the head)."""
    anc = ANCESTORS
    return np.concatenate([anc - anc[HEAD_JOINT][None], -anc[HEAD_JOINT][None]], 0)


PINNED = _pinned_map()


def body_outputs(ops: Any, rot6d, offsets, head_pos, hands=None, reach_mode: str = REACH_MODE):
    """Network 6D (B, 22, 6) -> local quaternions (B, 22, 4), joint positions (B, 22, 3) with
    the root pinned so the head joint lands on ``head_pos`` (B, 3) or (B, 1, 3), and the root
    translation (B, 3), as ``posegraph.body_outputs`` on numpy. The pin is folded into the
    ancestor sum: one constant (23, 22) product gives the joints relative to the head and the
    root. With ``hands`` (B, 2, 3) the arms then reach the hand positions in ``reach_mode``
    (``bpg.runtime.reach``; its frames are the global rotations FK already has)."""
    batch = tuple(rot6d.shape[:1])
    frame = sixd_to_frame(ops, rot6d)                             # (B, 22, 13)
    terms = global_terms(ops, frame, FRAME_LIFT[:, :9], FRAME_IDENTITY)
    bone = bones_from_terms(ops, terms, offsets)
    head = head_pos if len(head_pos.shape) == 3 else head_pos[:, None, :]
    rel = ops.const(PINNED, rot6d) @ bone + head
    joints, root = ops.split(rel, [NUM_JOINTS, 1], 1)
    quat = _shepperd(ops, frame, FRAME_LIFT)
    if hands is not None:
        frames_t = ops.reshape(ops.take(terms, FRAME_JOINTS, 1) @ ops.const(PROD_SUM, rot6d),
                               batch + (len(FRAME_JOINTS), 3, 3))  # rows of R^T: R^T itself
        quat, joints = reach_hands(ops, quat, joints, frames_t, hands, reach_mode)
    return quat, joints, ops.reshape(root, batch + (3,))


# ------------------------------------------------------------------------- window features

def _window_feature_maps() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constants of :func:`rotation_pair_features`, for unnormalised quaternions: (2, 16, 25)
    per half (current, previous pose) the columns of the 16 pairs of q's components whose
    product is ``[rot6d(F) |q_prev|^2 | the 18 terms of rot6d(F^T F_prev) | |q|^2
    |q_prev|^2]`` with ``F = |q|^2 R(q)`` (the quadratic forms of R and |q|^2 folded into the
    selections); (25, 12) the sum of each feature's terms (rot6d passed through) and (25, 1)
    the common denominator ``|q|^2 |q_prev|^2``."""
    pick = np.zeros((2, 10, 25))                        # from [F row-major | |q|^2]
    for k in range(6):                                  # rot6d: R[i, j], j = k // 3, i = k % 3
        pick[0, 3 * (k % 3) + k // 3, k] = 1.0
        pick[1, 9, k] = 1.0
    num = np.zeros((25, 12))
    num[np.arange(6), np.arange(6)] = 1.0
    for a in range(2):                                  # rows a < 2 of R^T R_prev
        for b in range(3):
            for k in range(3):                          # sum_k R[k, a] R_prev[k, b]
                p = 6 + (3 * a + b) * 3 + k
                pick[0, 3 * k + a, p] = 1.0
                pick[1, 3 * k + b, p] = 1.0
                num[p, 6 + 3 * a + b] = 1.0
    pick[:, 9, 24] = 1.0
    den = np.zeros((25, 1))
    den[24, 0] = 1.0
    return QUAT_FORMS_NORM @ pick, num, den


WF_PICK, WF_NUM, WF_DEN = _window_feature_maps()


def rotation_pair_features(ops: Any, q):
    """(B, 2, N, 4) current and previous quaternions -> (B, 1, N, 12)
    ``[rot6d(R) | rot6d(R_prev^T R)]``, as ``posegraph.rotation_pair_features``
    on numpy: the pairs of the quaternion's components, then every feature times the common
    denominator |q|^2 |q_prev|^2 (and that denominator) as one product of two constant
    selections (the quadratic forms of R(q) folded in) and constant sums, and one division:
    no 3x3 products, no transposes, the normalisation on the 12 features rather than on each
    half's ten entries (as precise as dividing the entries: the float32 features are within
    1.8e-7 / 2.4e-7 of the float64 reference on real windows)."""
    pairs = (q @ ops.const(PAIR_I, q)) * (q @ ops.const(PAIR_J, q))   # (B, 2, N, 16)
    cur, prev = ops.split(pairs @ ops.const(WF_PICK, q), [1, 1], 1)
    terms = cur * prev
    num = terms @ ops.const(WF_NUM, q)
    den = terms @ ops.const(WF_DEN, q)                      # two products: cheaper than a Split
    return num / ops.clamp_min(den, 1e-30)                 # (B, 1, N, 12)
