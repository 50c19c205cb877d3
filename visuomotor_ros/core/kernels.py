"""Compiled kernels of the learner's hot path (numba): the RLS bank, tile keys, Eq. 18.

These are the only implementations of their computations; the Python
modules (``rls``, ``tiles``, ``learner``) validate their inputs at the
boundary (shapes, NaN/Inf, slot ranges) and call them. Every kernel is
compiled eagerly, for the exact array types it is given, when this module is
imported (``cache=True``: the machine code is kept in ``__pycache__``, so
only the first import on a machine pays the compilation), never inside a
frame.

The RLS kernels apply Eqs. 14 and 16 as a sequence of rank-1 updates, one
per row, but blocked: for a slot's block of up to 16 rows the products
``H = A Sigma`` (Sigma's rows, since Sigma is symmetric) and ``G = A H^T``
(k x k) are formed once; the sequence of rank-1 updates then runs on k x k
numbers only (an elimination on G gives each row's ``a^T Sigma_{i-1} a``, its
innovation moved by the earlier rows and the triangular T with corrected
``h~ = T H``); ``h~ = T H`` is one triangular product and Sigma is downdated
once by the rank-k sum, on whole rows, kept exactly symmetric by the form of
the sum (``_downdate``). The sums are held in eight-lane vectors (explicit
SIMD below). In exact arithmetic the result is the sequence of k rank-1
updates (with forgetting too): the innovation of row i is corrected by the
parameter change of rows 1 to i-1.

Forgetting per rank-1 row with factor lambda, two kinds:

- exponential: ``Sigma <- (Sigma - g g^T / s) / lambda``, ``s = lambda + a^T Sigma a``;
  the information of every direction decays, so directions that are not
  excited wind up;
- directional (Kulhavy's; Bittanti, Bolzern and Campi 1990): only the
  information along the incoming row decays, ``Sigma^-1 <- Sigma^-1 + beta a a^T``
  with ``beta = 1 - (1 - lambda) / (a^T Sigma a)``, i.e. a fraction
  ``1 - lambda`` of the information along ``a`` is forgotten before the row is
  added with weight 1. Unexcited directions keep their information (no
  wind-up); a direction excited by rows of norm alpha settles at the
  information ``alpha^2 / (1 - lambda)``. The gain is the same as the
  exponential one (``theta += g e / s``); Sigma becomes ``Sigma - beta g g^T / s``.

With lambda = 1 both are the paper's rank-1 update.
"""

from llvmlite import ir
import numpy as np
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic, models, register_model

#: phi(I) of ``visuomotor.PHI_IDENTITY``, as the kernels use it.
_PHI_I = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
_P = 36

_BANK = ('Tuple((int64[::1], float64[::1], boolean[::1]))(float64[:, ::1], float64[:, :, ::1], '
         'int64[::1], float64[:, :, ::1], float64[:, ::1], float64, boolean, float64)')
_LEARN = ('Tuple((int64[::1], float64[::1], boolean[::1]))(float64[:, ::1], float64[:, :, ::1], '
          'int64[::1], int64[::1], float64[:, ::1], boolean, int64, float64, boolean, '
          'float64)')


_FASTMATH = {'reassoc', 'contract', 'nsz'}


# ------------------------------------------------ explicit SIMD: eight float64 lanes per register
# LLVM does not vectorise the RLS products well on its own (it cannot prove that the arrays
# do not overlap, and it fully unrolls loops of a known length into scalar code), so the
# RLS kernels hold their sums in vectors. A *panel* is five vectors: 40 columns of a row,
# the whole row of a 36 x 36 Sigma, kept in registers across a loop. Lanes past the end of
# a row are masked: never read, never written.
_LANES = 8
_PANEL = 5 * _LANES
_F8 = ir.VectorType(ir.DoubleType(), _LANES)
_I32 = ir.IntType(32)


class _Vector(types.Type):
    """Eight float64 lanes in one register (an LLVM ``<8 x double>``)."""

    def __init__(self):
        super().__init__(name='Vector8')


_VECTOR = _Vector()


@register_model(_Vector)
class _VectorModel(models.PrimitiveModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, _F8)


def _first_lanes(builder, count):
    """Return the mask ``lane < count`` (``count`` an intp; <= 0: none, >= 8: all)."""
    lanes = ir.VectorType(count.type, _LANES)
    one = builder.insert_element(ir.Constant(lanes, ir.Undefined), count, _I32(0))
    every = builder.shuffle_vector(one, ir.Constant(lanes, ir.Undefined),
                                   ir.Constant(ir.VectorType(_I32, _LANES), [0] * _LANES))
    return builder.icmp_signed('<', ir.Constant(lanes, list(range(_LANES))), every)


def _element_pointer(context, builder, aryty, ary, row, col):
    array = context.make_array(aryty)(context, builder, ary)
    return cgutils.get_item_pointer(context, builder, aryty, array, [row, col],
                                    wraparound=False)


@intrinsic
def _load(typingctx, a, row, col, count):
    """Return ``a[row, col:col + 8]`` of a 2-D float64 array, lanes ``>= count`` 0 (unread)."""
    def codegen(context, builder, sig, args):
        ptr = _element_pointer(context, builder, sig.args[0], args[0], args[1], args[2])
        mask = _first_lanes(builder, args[3])
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(_F8, [ptr.type, _I32, mask.type, _F8]),
            'llvm.masked.load.v8f64.p0')
        return builder.call(fn, [ptr, _I32(8), mask, ir.Constant(_F8, None)])
    return _VECTOR(a, types.intp, types.intp, types.intp), codegen


@intrinsic
def _store(typingctx, a, row, col, count, v):
    """Write the lanes ``< count`` of v to ``a[row, col:col + count]``."""
    def codegen(context, builder, sig, args):
        ptr = _element_pointer(context, builder, sig.args[0], args[0], args[1], args[2])
        mask = _first_lanes(builder, args[3])
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [_F8, ptr.type, _I32, mask.type]),
            'llvm.masked.store.v8f64.p0')
        builder.call(fn, [args[4], ptr, _I32(8), mask])
        return context.get_dummy_value()
    return types.void(a, types.intp, types.intp, types.intp, _VECTOR), codegen


@intrinsic
def _splat(typingctx, x):
    """Return x (a float) in every lane."""
    def codegen(context, builder, sig, args):
        x = context.cast(builder, args[0], sig.args[0], types.float64)
        one = builder.insert_element(ir.Constant(_F8, ir.Undefined), x, _I32(0))
        return builder.shuffle_vector(one, ir.Constant(_F8, ir.Undefined),
                                      ir.Constant(ir.VectorType(_I32, _LANES), [0] * _LANES))
    return _VECTOR(x), codegen


@intrinsic
def _fma(typingctx, a, b, c):
    """Return ``a * b + c`` lane by lane, rounded once."""
    def codegen(context, builder, sig, args):
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(_F8, [_F8, _F8, _F8]), 'llvm.fma.v8f64')
        return builder.call(fn, args)
    return _VECTOR(_VECTOR, _VECTOR, _VECTOR), codegen


@intrinsic
def _mul(typingctx, a, b):
    """Return ``a * b`` lane by lane."""
    def codegen(context, builder, sig, args):
        return builder.fmul(args[0], args[1])
    return _VECTOR(_VECTOR, _VECTOR), codegen


@intrinsic
def _add(typingctx, a, b):
    """Return ``a + b`` lane by lane."""
    def codegen(context, builder, sig, args):
        return builder.fadd(args[0], args[1])
    return _VECTOR(_VECTOR, _VECTOR), codegen


@intrinsic
def _prefetch(typingctx, a, index):
    """Ask for the line holding ``a.flat[index]`` (C-contiguous a) in L2; never faults.

    Locality hint 2 (``prefetcht1``): the line comes to the second-level
    cache, not the first (in a timing of this kernel's blocks, hint 3, into
    L1, was the slower of the two).
    """
    def codegen(context, builder, sig, args):
        ptr = builder.gep(context.make_array(sig.args[0])(context, builder, args[0]).data,
                          [args[1]])
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [ptr.type, _I32, _I32, _I32]),
            'llvm.prefetch.p0')
        builder.call(fn, [ptr, _I32(0), _I32(2), _I32(1)])
        return context.get_dummy_value()
    return types.void(a, types.intp), codegen


@njit(inline='always')
def _zero_panel():
    z = _splat(0.0)
    return z, z, z, z, z


@njit(inline='always')
def _load_panel(M, r, c, p):
    """Return ``M[r, c:c + 40]`` (columns ``>= p`` read as 0) as five vectors."""
    return (_load(M, r, c, p - c), _load(M, r, c + 8, p - c - 8),
            _load(M, r, c + 16, p - c - 16), _load(M, r, c + 24, p - c - 24),
            _load(M, r, c + 32, p - c - 32))


@njit(inline='always')
def _store_panel(M, r, c, p, x):
    """Write the five vectors x to ``M[r, c:min(c + 40, p)]``."""
    _store(M, r, c, p - c, x[0])
    _store(M, r, c + 8, p - c - 8, x[1])
    _store(M, r, c + 16, p - c - 16, x[2])
    _store(M, r, c + 24, p - c - 24, x[3])
    _store(M, r, c + 32, p - c - 32, x[4])


@njit(inline='always')
def _fma_panel(a, s, x):
    """Return ``a s + x`` for a vector a and panels s, x."""
    return (_fma(a, s[0], x[0]), _fma(a, s[1], x[1]), _fma(a, s[2], x[2]),
            _fma(a, s[3], x[3]), _fma(a, s[4], x[4]))


@njit(inline='always')
def _mul_panel(a, x):
    return _mul(a, x[0]), _mul(a, x[1]), _mul(a, x[2]), _mul(a, x[3]), _mul(a, x[4])


@njit(inline='always')
def _add_panel(x, y):
    return (_add(x[0], y[0]), _add(x[1], y[1]), _add(x[2], y[2]), _add(x[3], y[3]),
            _add(x[4], y[4]))


# ------------------------------------------------------------------------------- the RLS bank
#: Rows per sub-block of the RLS kernels: longer blocks are applied as several in turn.
_BLOCK = 16


@njit(inline='always')
def _aligned_zeros(rows, cols):
    """Return a C-contiguous (rows, cols) array of zeros whose rows start on 64-byte lines."""
    buf = np.zeros(rows * cols + _LANES)
    first = (-buf.ctypes.data % 64) // 8
    return buf[first:first + rows * cols].reshape((rows, cols))


@njit(inline='always')
def _rls_work(p):
    """Return the work arrays of :func:`_rows_update` for p parameters.

    Rows of p-vectors are padded to whole vectors and aligned (a vector
    never straddles two cache lines).
    """
    q = (p + _LANES - 1) // _LANES * _LANES
    return (_aligned_zeros(_BLOCK, q), _aligned_zeros(p, _BLOCK),
            _aligned_zeros(_BLOCK, _BLOCK), _aligned_zeros(_BLOCK, _BLOCK),
            _aligned_zeros(_BLOCK, q), _aligned_zeros(_BLOCK, q), np.zeros(_BLOCK),
            np.zeros(_BLOCK), _aligned_zeros(1, _BLOCK), np.zeros(_BLOCK, dtype=np.bool_),
            np.zeros(_BLOCK), _aligned_zeros(1, q), np.zeros(p))


@njit(inline='always')
def _prefetch_line(bank, ahead, line, lines):
    """Prefetch line ``line`` of the Sigma that starts at ``bank.flat[ahead]`` (none if -1)."""
    if ahead >= 0 and line < lines:
        _prefetch(bank, ahead + _LANES * line)


@njit(inline='always')
def _sigma_products(sigma, A, k, p, H, AT, bank, ahead, lines):
    """Write ``H[i] = Sigma a_i`` for the rows ``A[:k]`` and ``AT = A^T`` (p, k).

    Sums of Sigma's rows (it is symmetric); four rows a pass share each row
    of Sigma, their sums held in registers. Each step prefetches one line of
    the next slot's Sigma (``_prefetch_line``).
    """
    for c0 in range(0, p, _PANEL):
        i = 0
        while i + 4 <= k:
            x, y, z, w = _zero_panel(), _zero_panel(), _zero_panel(), _zero_panel()
            for c in range(p):
                _prefetch_line(bank, ahead, (i // 4) * p + c if c0 == 0 else lines, lines)
                s = _load_panel(sigma, c, c0, p)
                a0, a1, a2, a3 = A[i, c], A[i + 1, c], A[i + 2, c], A[i + 3, c]
                AT[c, i], AT[c, i + 1], AT[c, i + 2], AT[c, i + 3] = a0, a1, a2, a3
                x = _fma_panel(_splat(a0), s, x)
                y = _fma_panel(_splat(a1), s, y)
                z = _fma_panel(_splat(a2), s, z)
                w = _fma_panel(_splat(a3), s, w)
            _store_panel(H, i, c0, p, x)
            _store_panel(H, i + 1, c0, p, y)
            _store_panel(H, i + 2, c0, p, z)
            _store_panel(H, i + 3, c0, p, w)
            i += 4
        for i in range(i, k):
            x = _zero_panel()
            for c in range(p):
                AT[c, i] = A[i, c]
                x = _fma_panel(_splat(A[i, c]), _load_panel(sigma, c, c0, p), x)
            _store_panel(H, i, c0, p, x)


@njit(inline='always')
def _pair_products(sigma, A, k, p, points, H, AT):
    """Write ``H[i] = Sigma a_i`` and ``AT = A^T`` for the extended mode's rows, a pass a sample.

    A sample's rows are ``(u, 0, -x2 u)`` and ``(0, u, -y2 u)``
    (``kernels._ratio_rows``: ``u = A[2 s, :12]``, ``points[s] = (x2, y2)``),
    so ``H[2 s] = S_x u - x2 S_c u`` and ``H[2 s + 1] = S_y u - y2 S_c u``
    with ``S_x, S_y, S_c`` the row blocks of Sigma (its column blocks).
    """
    for j in range(k // 2):
        x = 2 * j
        for c in range(p):
            AT[c, x] = A[x, c]
            AT[c, x + 1] = A[x + 1, c]
        sx, sy, sc = _zero_panel(), _zero_panel(), _zero_panel()
        for m in range(12):
            u = _splat(A[x, m])
            sx = _fma_panel(u, _load_panel(sigma, m, 0, p), sx)
            sy = _fma_panel(u, _load_panel(sigma, 12 + m, 0, p), sy)
            sc = _fma_panel(u, _load_panel(sigma, 24 + m, 0, p), sc)
        _store_panel(H, x, 0, p, _fma_panel(_splat(-points[j, 0]), sc, sx))
        _store_panel(H, x + 1, 0, p, _fma_panel(_splat(-points[j, 1]), sc, sy))


@njit(inline='always')
def _gram(H, AT, k, p, G):
    """Write ``G[m, :k] = A h_m`` (``a_j^T Sigma a_m``, k x k), two rows a pass."""
    for m in range(0, k, 2):
        two = m + 1 < k
        x0, x1, x2, x3 = _splat(0.0), _splat(0.0), _splat(0.0), _splat(0.0)
        y0, y1, y2, y3 = x0, x1, x2, x3
        for c in range(0, p - 1, 2):                # two columns a step: shorter chains
            t0, t1 = _load(AT, c, 0, k), _load(AT, c, 8, k - 8)
            u0, u1 = _load(AT, c + 1, 0, k), _load(AT, c + 1, 8, k - 8)
            h, g = _splat(H[m, c]), _splat(H[m, c + 1])
            x0, x1, x2, x3 = _fma(h, t0, x0), _fma(h, t1, x1), _fma(g, u0, x2), _fma(g, u1, x3)
            if two:
                h, g = _splat(H[m + 1, c]), _splat(H[m + 1, c + 1])
                y0, y1 = _fma(h, t0, y0), _fma(h, t1, y1)
                y2, y3 = _fma(g, u0, y2), _fma(g, u1, y3)
        if p % 2:
            t0, t1 = _load(AT, p - 1, 0, k), _load(AT, p - 1, 8, k - 8)
            h = _splat(H[m, p - 1])
            x0, x1 = _fma(h, t0, x0), _fma(h, t1, x1)
            if two:
                h = _splat(H[m + 1, p - 1])
                y0, y1 = _fma(h, t0, y0), _fma(h, t1, y1)
        _store(G, m, 0, k, _add(x0, x2))
        _store(G, m, 8, k - 8, _add(x1, x3))
        if two:
            _store(G, m + 1, 0, k, _add(y0, y2))
            _store(G, m + 1, 8, k - 8, _add(y1, y3))


@njit(inline='always')
def _row_gains(e, k, lam, directional, live, G, T, C, F, moved):
    """Turn ``G`` into the rows' gains: ``T`` (``h~ = T H``), ``C`` (downdate), ``F`` (Eq. 14).

    The sequence of rank-1 updates on k x k numbers (an elimination on G):
    row j's corrected ``h~_j = Sigma_{j-1} a_j / scale`` is ``(T H)_j``, and
    the eliminated ``G[j, i]`` is ``h~_j . a_i``, so ``a_j^T Sigma_{j-1} a_j``,
    the innovation moved by rows 1 to j-1 (``moved``) and the rows' rank-1
    terms follow without touching p-vectors. A zero row (``live`` False) gets
    ``C = F = 0``. Returns the final exponential scale of Sigma
    (``Sigma_k = scale (Sigma_0 - sum_j C_j h~_j h~_j^T)``).

    Row j of T is zero past lane j, and only lanes from i on of G's row i
    are read later, so a step updates three of the four vectors.
    """
    for i in range(k):
        _store(T, i, 0, k, _splat(0.0))
        _store(T, i, 8, k - 8, _splat(0.0))
        T[i, i] = 1.0
        moved[0, i] = 0.0
    scale = 1.0
    for j in range(k):
        if not live[j]:
            C[j] = 0.0
            F[j] = 0.0
            continue
        eps = scale * G[j, j]                       # a^T Sigma_{j-1} a
        inverse = 1.0 / (lam + eps)
        F[j] = scale * (e[j] - moved[0, j]) * inverse   # Eq. 14, innovation at theta_{j-1}
        if directional:
            C[j] = (1.0 - (1.0 - lam) / eps) * inverse if eps > 0.0 else inverse
        else:
            C[j] = scale * inverse
            scale /= lam
        q0, q1 = _load(G, j, 0, k), _load(G, j, 8, k - 8)
        t0, t1 = _load(T, j, 0, k), _load(T, j, 8, k - 8)
        f = _splat(F[j])
        _store(moved, 0, 0, k, _fma(f, q0, _load(moved, 0, 0, k)))
        _store(moved, 0, 8, k - 8, _fma(f, q1, _load(moved, 0, 8, k - 8)))
        c = -C[j]
        if j < _LANES:
            for i in range(j + 1, k):
                v = _splat(c * G[j, i])
                _store(G, i, 0, k, _fma(v, q0, _load(G, i, 0, k)))
                _store(G, i, 8, k - 8, _fma(v, q1, _load(G, i, 8, k - 8)))
                _store(T, i, 0, k, _fma(v, t0, _load(T, i, 0, k)))
        else:
            for i in range(j + 1, k):
                v = _splat(c * G[j, i])
                _store(G, i, 8, k - 8, _fma(v, q1, _load(G, i, 8, k - 8)))
                _store(T, i, 0, k, _fma(v, t0, _load(T, i, 0, k)))
                _store(T, i, 8, k - 8, _fma(v, t1, _load(T, i, 8, k - 8)))
    return scale


@njit(inline='always')
def _corrected(H, T, C, F, k, p, U, V, dtheta):
    """Write ``h~ = T H`` (T unit lower triangular) as ``U, V`` and ``dtheta = sum F_i h~_i``.

    ``U[i] = sqrt|C_i| h~_i`` and ``V[i] = -sign(C_i) U[i]`` (the downdate's
    two factors); two rows a pass share the loads of H. A zero row has
    ``h~_i = 0`` and ``F_i = C_i = 0``. (The stores stay in line: a panel
    passed to a helper with a branch is spilled to memory.)
    """
    for c0 in range(0, p, _PANEL):
        d = _zero_panel()
        i = 0
        while i + 2 <= k:
            x, y = _load_panel(H, i, c0, p), _load_panel(H, i + 1, c0, p)
            for m in range(i):
                h = _load_panel(H, m, c0, p)
                x = _fma_panel(_splat(T[i, m]), h, x)
                y = _fma_panel(_splat(T[i + 1, m]), h, y)
            y = _fma_panel(_splat(T[i + 1, i]), _load_panel(H, i, c0, p), y)
            d = _fma_panel(_splat(F[i + 1]), y, _fma_panel(_splat(F[i]), x, d))
            w = np.sqrt(abs(C[i]))
            _store_panel(U, i, c0, p, _mul_panel(_splat(w), x))
            _store_panel(V, i, c0, p, _mul_panel(_splat(-w if C[i] > 0.0 else w), x))
            w = np.sqrt(abs(C[i + 1]))
            _store_panel(U, i + 1, c0, p, _mul_panel(_splat(w), y))
            _store_panel(V, i + 1, c0, p, _mul_panel(_splat(-w if C[i + 1] > 0.0 else w), y))
            i += 2
        if i < k:
            x = _load_panel(H, i, c0, p)
            for m in range(i):
                x = _fma_panel(_splat(T[i, m]), _load_panel(H, m, c0, p), x)
            d = _fma_panel(_splat(F[i]), x, d)
            w = np.sqrt(abs(C[i]))
            _store_panel(U, i, c0, p, _mul_panel(_splat(w), x))
            _store_panel(V, i, c0, p, _mul_panel(_splat(-w if C[i] > 0.0 else w), x))
        _store_panel(dtheta, 0, c0, p, d)


@njit(inline='always')
def _downdate(theta, sigma, k, p, U, V, C, scale, dtheta, bank, ahead, first, lines):
    """Apply Eq. 16 as one rank-k downdate of whole rows of Sigma, times scale; add dtheta.

    ``Sigma -= sum_i V[i, r] U[i]`` row by row, four rows a pass. Entry
    (r, c) and entry (c, r) are the same fused multiply-adds of the same
    products (``V[i, r] U[i, c] = -+U[i, r] U[i, c]``) in the same order, so
    Sigma stays exactly symmetric without a mirror pass. Prefetches lines
    ``first`` on of the next slot's Sigma, one a step, then the rest.
    """
    line = first
    r = 0
    while r + 4 <= p:
        for c0 in range(0, p, _PANEL):
            x, y = _load_panel(sigma, r, c0, p), _load_panel(sigma, r + 1, c0, p)
            z, w = _load_panel(sigma, r + 2, c0, p), _load_panel(sigma, r + 3, c0, p)
            for i in range(k):
                _prefetch_line(bank, ahead, line, lines)
                line += 1
                if C[i] != 0.0:
                    u = _load_panel(U, i, c0, p)
                    x = _fma_panel(_splat(V[i, r]), u, x)
                    y = _fma_panel(_splat(V[i, r + 1]), u, y)
                    z = _fma_panel(_splat(V[i, r + 2]), u, z)
                    w = _fma_panel(_splat(V[i, r + 3]), u, w)
            if scale != 1.0:
                f = _splat(scale)
                x, y, z, w = _mul_panel(f, x), _mul_panel(f, y), _mul_panel(f, z), _mul_panel(f, w)
            _store_panel(sigma, r, c0, p, x)
            _store_panel(sigma, r + 1, c0, p, y)
            _store_panel(sigma, r + 2, c0, p, z)
            _store_panel(sigma, r + 3, c0, p, w)
        r += 4
    for r in range(r, p):
        for c0 in range(0, p, _PANEL):
            x = _load_panel(sigma, r, c0, p)
            for i in range(k):
                if C[i] != 0.0:
                    x = _fma_panel(_splat(V[i, r]), _load_panel(U, i, c0, p), x)
            if scale != 1.0:
                x = _mul_panel(_splat(scale), x)
            _store_panel(sigma, r, c0, p, x)
    for line in range(line, lines):
        _prefetch_line(bank, ahead, line, lines)
    for c0 in range(0, p, _PANEL):
        _store_panel(theta, 0, c0, p, _add_panel(_load_panel(theta, 0, c0, p),
                                                 _load_panel(dtheta, 0, c0, p)))


@njit(inline='always')
def _rows_update(theta, sigma, s, A, e, k, p, lam, directional, work, ahead, points=None):
    """Apply the rows ``A[:k]`` (innovations ``e[:k]`` at the incoming theta) to slot s.

    ``theta`` (capacity, p) and ``sigma`` (capacity, p, p) are the bank, slot
    s updated in place; ``work`` is :func:`_rls_work`; ``ahead`` the flat
    index of the next slot's Sigma to prefetch (-1: none). p is passed on
    (the bank's 36 as a constant lets the compiler drop the lane masks).
    Rows go in sub-blocks of up to 16: products ``H = A Sigma`` and
    ``G = A H^T``, the gains on k x k numbers, ``h~ = T H``, one downdate. A
    later sub-block's innovations are moved by the earlier ones' parameter
    change. Zero rows are skipped (no update, no forgetting). A whole
    sub-block of 16 rows has its k x k steps compiled for k = 16 (their
    vectors unmasked; the same operations, so the same bits). Returns the
    rows applied and the sum of their squared innovations.
    """
    H, AT, G, T, U, V, C, F, moved, live, shifted, dtheta, total = work
    S = sigma[s]
    if ahead >= 0:                                  # the next slot's theta
        for c in range(0, p + _LANES, _LANES):
            _prefetch(theta, ahead // p + min(c, p - 1))
    lines = (p * p + _LANES - 1) // _LANES + 1
    count = 0
    square = 0.0
    total[:] = 0.0
    for i0 in range(0, k, _BLOCK):
        kb = min(_BLOCK, k - i0)
        for i in range(kb):
            live[i] = False
            for c in range(p):
                if A[i0 + i, c] != 0.0:
                    live[i] = True
                    break
            shifted[i] = e[i0 + i]
            if live[i]:
                count += 1
                square += e[i0 + i] * e[i0 + i]
                if i0 > 0:
                    for c in range(p):
                        shifted[i] -= A[i0 + i, c] * total[c]
        last = i0 + _BLOCK >= k
        if points is None:
            _sigma_products(S, A[i0:i0 + kb], kb, p, H, AT, sigma, ahead if last else -1, lines)
            first = (kb // 4) * p
        else:
            _pair_products(S, A[i0:i0 + kb], kb, p, points[i0 // 2:], H, AT)
            first = 0
        if kb == _BLOCK:    # a whole sub-block: k a constant, the k-lane masks drop out
            _gram(H, AT, _BLOCK, p, G)
            scale = _row_gains(shifted, _BLOCK, lam, directional, live, G, T, C, F, moved)
        else:
            _gram(H, AT, kb, p, G)
            scale = _row_gains(shifted, kb, lam, directional, live, G, T, C, F, moved)
        _corrected(H, T, C, F, kb, p, U, V, dtheta)
        _downdate(theta[s:s + 1], S, kb, p, U, V, C, scale, dtheta, sigma,
                  ahead if last else -1, first, lines)
        if not last:
            for c in range(p):
                total[c] += dtheta[0, c]
    return count, square


@njit(cache=True)
def _slot_forgetting(sigma, lam, directional, max_trace):
    """Return the forgetting factor of one slot: exponential forgetting stops over max_trace."""
    if directional or lam == 1.0:
        return lam
    trace = 0.0
    for r in range(sigma.shape[0]):
        trace += sigma[r, r]
    return lam if trace < max_trace else 1.0


@njit(cache=True)
def _positive_diagonal(sigma):
    for r in range(sigma.shape[0]):
        if not sigma[r, r] > 0.0:
            return False
    return True


@njit('int64(int64[::1], boolean[::1])', cache=True)
def slot_fault(slots, active):
    """Return what is wrong with the ``slots`` (b,) of an update of a bank of ``active`` slots.

    0: nothing; 1: a slot out of range; 2: a slot repeated; 3: a slot not
    bootstrapped (checked in this order, each over all slots).
    """
    b = slots.shape[0]
    for n in range(b):
        if slots[n] < 0 or slots[n] >= active.shape[0]:
            return 1
    ordered = np.sort(slots)
    for n in range(1, b):
        if ordered[n] == ordered[n - 1]:
            return 2
    for n in range(b):
        if not active[slots[n]]:
            return 3
    return 0


@njit(_BANK, cache=True)
def bank_update(theta, sigma, slots, rows, innovations, lam, directional, max_trace):
    """Blocks of rank-1 updates (Eqs. 14, 16) of distinct ``slots`` of a bank, in place.

    Parameters
    ----------
    theta : array, shape (capacity, p)
    sigma : array, shape (capacity, p, p)
    slots : array of int64, shape (b,)
        Distinct, valid slots (checked by the caller).
    rows : array, shape (b, k, p)
    innovations : array, shape (b, k)
    lam : float
        Forgetting factor per row.
    directional : bool
        Directional (True) or exponential forgetting.
    max_trace : float
        Exponential forgetting is suspended for a slot whose ``trace(Sigma)``
        is at least this when the call starts.

    Returns
    -------
    live : array of int64, shape (b,)
        Non-zero rows applied per slot.
    square : array, shape (b,)
        Sum of their squared innovations.
    bad : array of bool, shape (b,)
        Slots whose Sigma has a non-positive diagonal entry after the update.
    """
    b, k, p = rows.shape
    live = np.zeros(b, dtype=np.int64)
    square = np.zeros(b)
    bad = np.zeros(b, dtype=np.bool_)
    work = _rls_work(p)
    for n in range(b):
        s = slots[n]
        forget = _slot_forgetting(sigma[s], lam, directional, max_trace)
        ahead = slots[n + 1] * p * p if n + 1 < b else -1
        if p == _P:                                 # the learner's banks: p a constant
            live[n], square[n] = _rows_update(theta, sigma, s, rows[n], innovations[n], k, _P,
                                              forget, directional, work, ahead)
        else:
            live[n], square[n] = _rows_update(theta, sigma, s, rows[n], innovations[n], k, p,
                                              forget, directional, work, ahead)
        bad[n] = not _positive_diagonal(sigma[s])
    return live, square, bad


@njit(inline='always')
def _ratio_prediction(psi, sample):
    """Return ``D, x2, y2`` of one sample (phi, p1, p2) in the depth-ratio form.

    ``visuomotor.ratio_prediction_jacobian``: ``x2 = (x1 + psi_x . d) / D``,
    ``D = 1 + psi_c . d``, ``d = phi - phi(I)``.
    """
    D = 1.0
    ux = 0.0
    uy = 0.0
    for m in range(12):
        d = sample[m] - _PHI_I[m]
        D += psi[24 + m] * d
        ux += psi[m] * d
        uy += psi[12 + m] * d
    return D, (sample[12] + ux) / D, (sample[13] + uy) / D


@njit(inline='always')
def _ratio_rows(sample, D, x2, y2, A, e, i):
    """Write a sample's prediction rows into ``A[i:i+2]`` (zeros kept) and ``p2 - predicted``.

    ``visuomotor.ratio_prediction_jacobian``'s rows: those of
    ``ratio_regressor`` at the predicted point, over D.
    """
    for m in range(12):
        d = (sample[m] - _PHI_I[m]) / D
        A[i, m] = d
        A[i + 1, 12 + m] = d
        A[i, 24 + m] = -x2 * d
        A[i + 1, 24 + m] = -y2 * d
    e[i] = sample[14] - x2
    e[i + 1] = sample[15] - y2


@njit(cache=True)
def _sample_rows(params, sample, extended, A, e, i):
    """Write the two rows of one sample (phi 12, p1 2, p2 2) at ``params`` into A[i:i+2], e.

    Returns the predicted point ``(x2, y2)`` of the extended mode's rows (0
    for zero rows and in the paper mode).
    """
    for r in range(_P):
        A[i, r] = 0.0
        A[i + 1, r] = 0.0
    e[i] = 0.0
    e[i + 1] = 0.0
    if extended:
        D, x2, y2 = _ratio_prediction(params, sample)
        if D > 0.0:
            _ratio_rows(sample, D, x2, y2, A, e, i)
            return x2, y2
    else:
        # Eq. 12's rows (visuomotor._regressor) and their innovation b - A theta.
        ex = sample[14] - sample[12]
        ey = sample[15] - sample[13]
        for m in range(12):
            d = sample[m] - _PHI_I[m]
            cx = -(sample[14] * sample[m] - sample[12] * _PHI_I[m])
            cy = -(sample[15] * sample[m] - sample[13] * _PHI_I[m])
            A[i, m] = d
            A[i + 1, 12 + m] = d
            A[i, 24 + m] = cx
            A[i + 1, 24 + m] = cy
            ex -= d * params[m] + cx * params[24 + m]
            ey -= d * params[12 + m] + cy * params[24 + m]
        e[i] = ex
        e[i + 1] = ey
    return 0.0, 0.0


@njit(_LEARN, cache=True)
def learn_samples(theta, sigma, slots, starts, samples, extended, max_block, lam, directional,
                  max_trace):
    """Apply the learner's rank-1 updates: each slot's samples, in blocks of ``max_block``.

    The rows of a block are built at the slot's parameters after the previous
    block (``visuomotor.ratio_prediction_jacobian`` rows and innovations
    ``p2 - predicted`` if ``extended``, Eq. 12's rows and ``b - A theta``
    otherwise; a sample whose predicted depth ratio is not positive gives zero
    rows), then applied as rank-1 updates (:func:`bank_update`).

    Parameters
    ----------
    theta, sigma : arrays, shapes (capacity, 36), (capacity, 36, 36)
    slots : array of int64, shape (b,)
        Distinct, valid slots (checked by the caller).
    starts : array of int64, shape (b + 1,)
        Slot n owns ``samples[starts[n]:starts[n + 1]]``.
    samples : array, shape (m, 16)
        ``phi (12), p1 (2), p2 (2)`` in normalised image coordinates.
    extended : bool
    max_block : int
    lam, directional, max_trace : as :func:`bank_update`.

    Returns
    -------
    live, square, bad : as :func:`bank_update`.
    """
    b = slots.shape[0]
    live = np.zeros(b, dtype=np.int64)
    square = np.zeros(b)
    bad = np.zeros(b, dtype=np.bool_)
    k = 2 * max_block
    A = np.empty((k, _P))
    e = np.empty(k)
    work = _rls_work(_P)
    points = np.zeros((max_block, 2))
    for n in range(b):
        s = slots[n]
        forget = _slot_forgetting(sigma[s], lam, directional, max_trace)
        for first in range(starts[n], starts[n + 1], max_block):
            last = min(first + max_block, starts[n + 1])
            for j in range(first, last):
                points[j - first] = _sample_rows(theta[s], samples[j], extended, A, e,
                                                 2 * (j - first))
            ahead = slots[n + 1] * _P * _P if n + 1 < b and last == starts[n + 1] else -1
            if extended:
                count, sq = _rows_update(theta, sigma, s, A, e, 2 * (last - first), _P, forget,
                                         directional, work, ahead, points)
            else:
                count, sq = _rows_update(theta, sigma, s, A, e, 2 * (last - first), _P, forget,
                                         directional, work, ahead)
            live[n] += count
            square[n] += sq
        bad[n] = not _positive_diagonal(sigma[s])
    return live, square, bad


@njit('Tuple((int64[::1], int64[::1], int64[::1]))(int64[::1])', cache=True)
def group_slots(slots):
    """Group samples by tile: ``(order, unique, starts)`` of ``slots`` (m,), non-negative.

    ``order`` (m,) is the stable sort of ``slots`` (``np.argsort(kind='stable')``,
    here a counting sort); ``unique`` (u,) the distinct slots in increasing
    order; tile ``unique[n]`` owns ``order[starts[n]:starts[n + 1]]`` (``starts`` (u + 1,)).
    """
    m = slots.shape[0]
    size = 0
    for n in range(m):
        size = max(size, slots[n] + 1)
    first = np.zeros(size + 1, dtype=np.int64)
    for n in range(m):
        first[slots[n] + 1] += 1
    u = 0
    for v in range(size):
        u += first[v + 1] > 0
        first[v + 1] += first[v]
    unique = np.empty(u, dtype=np.int64)
    starts = np.empty(u + 1, dtype=np.int64)
    u = 0
    for v in range(size):
        if first[v + 1] > first[v]:
            unique[u] = v
            starts[u] = first[v]
            u += 1
    starts[u] = m
    order = np.empty(m, dtype=np.int64)
    for n in range(m):
        order[first[slots[n]]] = n
        first[slots[n]] += 1
    return order, unique, starts


@njit('boolean[::1](int64[::1], int64[::1], int64, int64, int64, int64)', cache=True)
def pending_due(slots, ticks, tick, max_block, max_delay, limit):
    """Return the mask (k,) of deferred samples due (``tile_learner.PendingSamples.due``).

    A sample is due when its tile has ``max_block`` samples pending or its
    oldest pending one arrived at ``tick - max_delay`` or before; with
    ``limit >= 0`` only the first ``limit // 2`` due samples in the stable
    order of their ticks stay due. ``slots`` (k,) are non-negative.
    """
    k = slots.shape[0]
    size = 0
    for n in range(k):
        size = max(size, slots[n] + 1)
    count = np.zeros(size, dtype=np.int64)
    oldest = np.full(size, np.iinfo(np.int64).max)
    for n in range(k):
        count[slots[n]] += 1
        oldest[slots[n]] = min(oldest[slots[n]], ticks[n])
    due = np.empty(k, dtype=np.bool_)
    for n in range(k):
        due[n] = count[slots[n]] >= max_block or oldest[slots[n]] <= tick - max_delay
    if limit >= 0:
        index = np.flatnonzero(due)
        ordered = True                  # the deferral appends: ticks come in order
        for n in range(1, k):
            if ticks[n] < ticks[n - 1]:
                ordered = False
                break
        if ordered:
            for n in range(limit // 2, index.shape[0]):
                due[index[n]] = False
            return due
        order = np.argsort(ticks[index], kind='mergesort')
        due[:] = False
        for n in range(min(limit // 2, index.shape[0])):
            due[index[order[n]]] = True
    return due


@njit('int64[:, ::1](float64[:, ::1], float64[:, ::1], float64[::1], int64, int64)', cache=True)
def tile_keys(states, offsets, widths, bits, bias):
    """Return the key (Eq. 17) of every tile of every state, shape (m, N).

    ``key = tiling << 4 bits | c_0 + bias << 3 bits | ... | c_3 + bias`` with
    ``c_d = floor((s_d + offsets[n, d]) / widths[d])``; the caller checks the range.
    """
    m = states.shape[0]
    N = offsets.shape[0]
    keys = np.empty((m, N), dtype=np.int64)
    for i in range(m):
        for n in range(N):
            key = np.int64(n)
            for d in range(4):
                c = np.int64(np.floor((states[i, d] + offsets[n, d]) / widths[d])) + bias
                key = (key << bits) | c
            keys[i, n] = key
    return keys


@njit('Tuple((float64[:, ::1], int64[::1]))(float64[:, :, ::1], boolean[:, ::1], '
      'float64[:, ::1])', cache=True)
def tile_average(values, active, weights):
    """Return Eq. 18, the weighted mean of the active tiles (m, N, p): (m, p), count (m,).

    NaN where no tile is active (or their weights sum to 0).
    """
    m, N, p = values.shape
    mean = np.zeros((m, p))
    count = np.zeros(m, dtype=np.int64)
    for i in range(m):
        norm = 0.0
        for n in range(N):
            if active[i, n]:
                count[i] += 1
                w = weights[i, n]
                norm += w
                for r in range(p):
                    mean[i, r] += w * values[i, n, r]
        for r in range(p):
            mean[i, r] = mean[i, r] / norm if count[i] > 0 and norm != 0.0 else np.nan
    return mean, count


# ------------------------------------------------------------------ the servo's solve (Sec. VI)
#: Loss codes of :func:`solver_refine` (``solver.LOSSES`` in this order).
LINEAR, HUBER, CAUCHY = 0, 1, 2


@njit('Tuple((float64[::1], float64[:, :, ::1], float64[:, ::1]))(float64[:, :, ::1], '
      'float64[:, ::1], float64[:, ::1], float64[:, ::1])', cache=True)
def solver_residual(thetas, current, goal, H):
    """Return predicted minus goal (4 n,), the predictions (n, 2, 2) and denominators (n, 2).

    Eq. 12 solved for the new point (``visuomotor.predict``) for every target
    ``thetas`` (n, 2, 36) from ``current`` (n, 4) under the motion ``H`` (4, 4).
    """
    n = thetas.shape[0]
    phi = np.empty(12)
    for j in range(4):
        for i in range(3):
            phi[3 * j + i] = H[i, j]
    r = np.empty(4 * n)
    predicted = np.empty((n, 2, 2))
    denominator = np.empty((n, 2))
    for i in range(n):
        for c in range(2):
            w1 = 0.0
            w2 = 0.0
            ux = 0.0
            uy = 0.0
            for m in range(12):
                d = phi[m] - _PHI_I[m]
                w1 += thetas[i, c, 24 + m] * _PHI_I[m]
                w2 += thetas[i, c, 24 + m] * phi[m]
                ux += thetas[i, c, m] * d
                uy += thetas[i, c, 12 + m] * d
            D = 1.0 + w2
            x = (current[i, 2 * c] * (1.0 + w1) + ux) / D
            y = (current[i, 2 * c + 1] * (1.0 + w1) + uy) / D
            predicted[i, c, 0] = x
            predicted[i, c, 1] = y
            denominator[i, c] = D
            r[4 * i + 2 * c] = x - goal[i, 2 * c]
            r[4 * i + 2 * c + 1] = y - goal[i, 2 * c + 1]
    return r, predicted, denominator


@njit('float64[:, ::1](float64[:, ::1])', cache=True)
def features_jacobian(H):
    """Return d phi(exp(xi) H) / d xi at xi = 0 (12, 6), ``xi = (v, w)``: ``d r_i = w x r_i``."""
    D = np.zeros((12, 6))
    for j in range(4):
        a, b, c = H[0, j], H[1, j], H[2, j]
        # -[col]x: the rows of d col / d w
        D[3 * j, 4], D[3 * j, 5] = c, -b
        D[3 * j + 1, 3], D[3 * j + 1, 5] = -c, a
        D[3 * j + 2, 3], D[3 * j + 2, 4] = b, -a
    for i in range(3):
        D[9 + i, i] = 1.0
    return D


@njit('float64[:, ::1](float64[:, :, ::1], float64[:, :, ::1], float64[:, ::1], '
      'float64[:, ::1])', cache=True)
def solver_jacobian(thetas, predicted, denominator, H):
    """Return d(predicted) / d xi (4 n, 6) for the left perturbation ``exp(xi) H``.

    ``d x2 / d phi = (theta_x - x2 theta_c) / (1 + w2)`` chained with :func:`features_jacobian`.
    """
    n = thetas.shape[0]
    D = features_jacobian(H)
    J = np.zeros((4 * n, 6))
    for i in range(n):
        for c in range(2):
            for k in range(2):
                row = 4 * i + 2 * c + k
                for m in range(12):
                    d = (thetas[i, c, 12 * k + m]
                         - predicted[i, c, k] * thetas[i, c, 24 + m]) / denominator[i, c]
                    for q in range(6):
                        J[row, q] += d * D[m, q]
    return J


@njit(cache=True)
def _target_weights(rw, loss, scale, out):
    """IRLS weights ``rho'(m) / (2 m)`` per target norm m of the residuals ``rw`` (4 n,)."""
    for i in range(rw.shape[0] // 4):
        m = 0.0
        for j in range(4):
            m += rw[4 * i + j] ** 2
        m = np.sqrt(m)
        if loss == LINEAR:
            w = 1.0
        elif loss == HUBER:
            w = 1.0 if m <= scale else scale / max(m, 1e-300)
        else:
            w = 1.0 / (1.0 + (m / scale) ** 2)
        for j in range(4):
            out[4 * i + j] = w


@njit(cache=True)
def _cost(rw, loss, scale):
    """Return ``sum rho(m_i)`` over the targets' residual norms (``|r|^2`` if linear)."""
    total = 0.0
    for i in range(rw.shape[0] // 4):
        m2 = 0.0
        for j in range(4):
            m2 += rw[4 * i + j] ** 2
        if loss == LINEAR:
            total += m2
        elif loss == HUBER:
            m = np.sqrt(m2)
            total += m2 if m <= scale else 2.0 * scale * m - scale ** 2
        else:
            total += scale ** 2 * np.log1p(m2 / scale ** 2)
    return total


@njit(cache=True)
def _solve6(A, b, x):
    """Solve ``A x = b`` (6 x 6) by Gaussian elimination with pivoting; False if singular."""
    M = A.copy()
    y = b.copy()
    for k in range(6):
        p = k
        for i in range(k + 1, 6):
            if abs(M[i, k]) > abs(M[p, k]):
                p = i
        if not abs(M[p, k]) > 0.0:
            return False
        if p != k:
            for j in range(6):
                M[k, j], M[p, j] = M[p, j], M[k, j]
            y[k], y[p] = y[p], y[k]
        for i in range(k + 1, 6):
            f = M[i, k] / M[k, k]
            for j in range(k, 6):
                M[i, j] -= f * M[k, j]
            y[i] -= f * y[k]
    for k in range(5, -1, -1):
        s = y[k]
        for j in range(k + 1, 6):
            s -= M[k, j] * x[j]
        x[k] = s / M[k, k]
    return True


@njit(cache=True)
def _twist_times(step, H):
    """Return ``transform_from_twist(step) @ H``: ``R = exp([w]x)`` (Rodrigues), ``t = v``."""
    w0, w1, w2 = step[3], step[4], step[5]
    angle = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    K = np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])
    KK = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for m in range(3):
                KK[i, j] += K[i, m] * K[m, j]
    if angle < 1e-8:
        a, b = 1.0, 0.5
    else:
        a, b = np.sin(angle) / angle, (1.0 - np.cos(angle)) / angle ** 2
    E = np.eye(4)
    for i in range(3):
        for j in range(3):
            E[i, j] += a * K[i, j] + b * KK[i, j]
        E[i, 3] = step[i]
    out = np.zeros((4, 4))
    for i in range(4):
        for j in range(4):
            for m in range(4):
                out[i, j] += E[i, m] * H[m, j]
    return out


@njit(inline='always')
def _normal_equations(J, row_weights, irls, rw, gradient, normal):
    """Write the IRLS-weighted gradient ``J^T W r`` (6,) and normal matrix ``J^T W J`` (6, 6)."""
    m = rw.shape[0]
    for p in range(6):
        g = 0.0
        for i in range(m):
            g += J[i, p] * row_weights[i] * irls[i] * rw[i]
        gradient[p] = g
        for q in range(6):
            s = 0.0
            for i in range(m):
                s += J[i, p] * J[i, q] * row_weights[i] ** 2 * irls[i]
            normal[p, q] = s


@njit('Tuple((float64[:, ::1], float64))(float64[:, :, ::1], float64[:, ::1], float64[:, ::1], '
      'float64[::1], float64[:, ::1], int64, float64, int64, float64)', cache=True)
def solver_refine(thetas, current, goal, row_weights, H, loss, scale, max_iterations,
                  tolerance):
    """Levenberg-Marquardt (IRLS if robust) on SE(3) from ``H``; return ``(H, cost)``.

    Each iteration weighs the targets by the loss (IRLS), solves the damped
    normal equations for a twist, accepts the step if it lowers the cost with
    every point still in front (damping / 10), else retries (damping x 10);
    it stops when a step is below ``tolerance`` in both parts, when no step
    lowers the cost, or after ``max_iterations``. H's rotation is not
    re-projected here (:func:`_rigid` does). The normal equations are an
    inlined helper; the damped step and the in-front check stay in this body:
    as ``inline='always'`` helpers too they made it 2.3-2.5 % slower (CPU time,
    paired runs of 60 refinements; the normal equations' helper alone: within
    noise).
    """
    r, predicted, denominator = solver_residual(thetas, current, goal, H)
    m = r.shape[0]
    cost = _cost(r * row_weights, loss, scale)
    damping = 1e-6
    irls = np.empty(m)
    normal = np.empty((6, 6))
    trial = np.empty((6, 6))
    gradient = np.empty(6)
    step = np.empty(6)
    for _ in range(max_iterations):
        J = solver_jacobian(thetas, predicted, denominator, H)
        rw = r * row_weights
        _target_weights(rw, loss, scale, irls)
        _normal_equations(J, row_weights, irls, rw, gradient, normal)
        while True:
            for p in range(6):
                for q in range(6):
                    trial[p, q] = normal[p, q]
                trial[p, p] += damping * normal[p, p]
            if not _solve6(trial, gradient, step):
                return H, cost
            small = True
            for p in range(6):
                step[p] = -step[p]
            if np.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2) >= tolerance or np.sqrt(
                    step[3] ** 2 + step[4] ** 2 + step[5] ** 2) >= tolerance:
                small = False
            H_new = _twist_times(step, H)
            r_new, predicted_new, denominator_new = solver_residual(thetas, current, goal, H_new)
            in_front = True
            for i in range(denominator.shape[0]):
                for c in range(2):
                    if not denominator_new[i, c] * denominator[i, c] > 0.0:
                        in_front = False
            cost_new = _cost(r_new * row_weights, loss, scale) if in_front else np.inf
            if cost_new <= cost:
                break
            damping *= 10.0
            if damping > 1e12 or small:     # no step lowers the cost: converged
                return H, cost
        damping = max(damping / 10.0, 1e-12)
        H, r, predicted, denominator, cost = H_new, r_new, predicted_new, denominator_new, cost_new
        if small:
            break
    return H, cost


@njit(cache=True)
def _rigid(H):
    """Return ``H`` (4, 4) with its rotation block replaced by the nearest rotation.

    Products of steps drift from SO(3) by rounding only, so the block ``R``
    is near a rotation with ``det R > 0``; its nearest rotation (the
    orthogonal polar factor, what an SVD gives) is the limit of Newton's
    iteration ``R <- (R + R^-T) / 2``, which converges quadratically from
    there (``R^-T`` is the cofactor matrix over the determinant).
    """
    out = H.copy()
    R = H[:3, :3].copy()
    C = np.empty((3, 3))
    for _ in range(30):
        for i in range(3):
            for j in range(3):
                i1, i2, j1, j2 = (i + 1) % 3, (i + 2) % 3, (j + 1) % 3, (j + 2) % 3
                C[i, j] = R[i1, j1] * R[i2, j2] - R[i1, j2] * R[i2, j1]
        det = R[0, 0] * C[0, 0] + R[0, 1] * C[0, 1] + R[0, 2] * C[0, 2]
        change = 0.0
        for i in range(3):
            for j in range(3):
                value = 0.5 * (R[i, j] + C[i, j] / det)
                change = max(change, abs(value - R[i, j]))
                out[i, j] = value
        R[:, :] = out[:3, :3]
        if not change > 1e-15:
            break
    return out


@njit(cache=True)
def _solve_from(thetas, current, goal, row_weights, H, loss, scale, max_iterations, tolerance):
    """Return ``(H, cost)`` refined from ``H``; Cauchy's also from Huber's, the lower cost.

    The redescending loss is not convex: it runs from the start and from the
    (convex) Huber solution; on equal costs the run from the start wins.
    """
    H1, cost1 = solver_refine(thetas, current, goal, row_weights, H, loss, scale,
                              max_iterations, tolerance)
    H1 = _rigid(H1)
    if loss != CAUCHY:
        return H1, cost1
    Hh, _ = solver_refine(thetas, current, goal, row_weights, H, HUBER, scale,
                          max_iterations, tolerance)
    H2, cost2 = solver_refine(thetas, current, goal, row_weights, _rigid(Hh), CAUCHY, scale,
                              max_iterations, tolerance)
    if cost2 < cost1:
        return _rigid(H2), cost2
    return H1, cost1


@njit(cache=True)
def _rms(thetas, current, goal, H):
    """Return the RMS (px) of predicted minus goal over all 4 n coordinates (unweighted)."""
    r = solver_residual(thetas, current, goal, H)[0]
    return np.sqrt(np.mean(r * r))


@njit('Tuple((float64[:, ::1], float64))(float64[:, :, ::1], float64[:, ::1], float64[:, ::1], '
      'float64[::1], float64[:, ::1], boolean, int64, float64, int64, float64, float64)',
      cache=True)
def solver_solve(thetas, current, goal, row_weights, start, has_start, loss, scale,
                 max_iterations, tolerance, restart_px):
    """Return the best motion (4, 4) from the linear ``start`` and the identity, and its RMS.

    The refinement (``solver.solve_transform``): Levenberg-Marquardt (IRLS if
    robust, :func:`solver_refine`) on SE(3), each result's rotation projected
    (:func:`_rigid`). The run from ``start`` (if ``has_start``) counts only if
    it keeps every point in front of the cameras; the identity is tried when
    there is none or it ends with an RMS above ``restart_px``; the lower cost
    wins. Loss codes as :func:`solver_refine`'s.
    """
    identity = np.eye(4)
    front = solver_residual(thetas, current, goal, identity)[2]
    found = False
    best, cost = identity, np.inf
    if has_start:
        moved = solver_residual(thetas, current, goal, start)[2]
        found = True
        for i in range(front.shape[0]):
            for c in range(2):
                if not moved[i, c] * front[i, c] > 0.0:
                    found = False
        if found:
            best, cost = _solve_from(thetas, current, goal, row_weights, start, loss, scale,
                                     max_iterations, tolerance)
    if not found or _rms(thetas, current, goal, best) > restart_px:
        other, other_cost = _solve_from(thetas, current, goal, row_weights, identity, loss,
                                        scale, max_iterations, tolerance)
        if not found or other_cost < cost:
            best, cost = other, other_cost
    return best, _rms(thetas, current, goal, best)


@njit(cache=True)
def _jacobi_svd(A):
    """Return ``(W, V)`` with ``A V = W`` (m, k), W's columns orthogonal: one-sided Jacobi.

    Hestenes' method: Givens rotations of column pairs of ``A`` (m, k), m >= k,
    accumulated in ``V`` (k, k, orthogonal, det +1), until every pair is
    orthogonal to rounding. The singular values are the norms of W's columns
    (unsorted), the left singular vectors those columns over their norms; the
    singular values are accurate to rounding relative to the largest, as
    LAPACK's.
    """
    m, k = A.shape
    W = A.copy()
    V = np.eye(k)
    for _ in range(60):
        rotated = False
        for p in range(k - 1):
            for q in range(p + 1, k):
                alpha = 0.0
                beta = 0.0
                gamma = 0.0
                for i in range(m):
                    alpha += W[i, p] * W[i, p]
                    beta += W[i, q] * W[i, q]
                    gamma += W[i, p] * W[i, q]
                if not abs(gamma) > 1e-15 * np.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = 1.0 / (abs(zeta) + np.sqrt(1.0 + zeta * zeta))
                if zeta < 0.0:
                    t = -t
                c = 1.0 / np.sqrt(1.0 + t * t)
                s = c * t
                for i in range(m):
                    wp, wq = W[i, p], W[i, q]
                    W[i, p] = c * wp - s * wq
                    W[i, q] = s * wp + c * wq
                for i in range(k):
                    vp, vq = V[i, p], V[i, q]
                    V[i, p] = c * vp - s * vq
                    V[i, q] = s * vp + c * vq
        if not rotated:
            break
    return W, V


@njit(cache=True)
def _column_norms(W):
    """Return the Euclidean norm of each column of ``W`` (m, k), shape (k,)."""
    m, k = W.shape
    out = np.empty(k)
    for j in range(k):
        total = 0.0
        for i in range(m):
            total += W[i, j] * W[i, j]
        out[j] = np.sqrt(total)
    return out


@njit('int64(float64[:, ::1], float64)', cache=True)
def solver_rank(J, tolerance):
    """Return the rank of ``J`` (m, k) with its columns scaled to unit norm.

    A zero column does not count; with none, the singular values above
    ``tolerance`` times the largest (:func:`_jacobi_svd`).
    """
    m, k = J.shape
    scale = _column_norms(J)
    nonzero = 0
    for j in range(k):
        if scale[j] != 0.0:
            nonzero += 1
    if nonzero < k:
        return nonzero
    scaled = np.empty((m, k))
    for i in range(m):
        for j in range(k):
            scaled[i, j] = J[i, j] / scale[j]
    s = _column_norms(_jacobi_svd(scaled)[0])
    rank = 0
    for j in range(k):
        if s[j] > tolerance * s.max():
            rank += 1
    return rank


@njit('int64(float64[:, :, ::1], float64[:, ::1], float64[:, ::1], float64[::1], float64)',
      cache=True)
def solver_image_rank(thetas, current, goal, row_weights, tolerance):
    """Return the :func:`solver_rank` of the row-weighted image Jacobian (4 n, 6) at identity."""
    identity = np.eye(4)
    _, predicted, denominator = solver_residual(thetas, current, goal, identity)
    J = solver_jacobian(thetas, predicted, denominator, identity)
    for i in range(J.shape[0]):
        for q in range(6):
            J[i, q] *= row_weights[i]
    return solver_rank(J, tolerance)


@njit(cache=True)
def _nearest_rotation(M):
    """Return the rotation nearest to ``M`` (3, 3) in the Frobenius norm (det +1).

    ``U diag(1, 1, det(U V^T)) V^T`` of the SVD ``M = U S V^T``; with V of det
    +1 (:func:`_jacobi_svd`), that is U with the column of the smallest
    singular value replaced by the cross product of the other two, times V^T.
    """
    W, V = _jacobi_svd(M)
    s = _column_norms(W)
    low = 0
    for j in range(1, 3):
        if s[j] < s[low]:
            low = j
    U = np.empty((3, 3))
    for j in range(3):
        if j != low:
            for i in range(3):
                U[i, j] = W[i, j] / s[j]
    a, b = (low + 1) % 3, (low + 2) % 3
    U[0, low] = U[1, a] * U[2, b] - U[2, a] * U[1, b]
    U[1, low] = U[2, a] * U[0, b] - U[0, a] * U[2, b]
    U[2, low] = U[0, a] * U[1, b] - U[1, a] * U[0, b]
    R = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for m in range(3):
                R[i, j] += U[i, m] * V[j, m]
    return R


@njit('Tuple((float64[:, ::1], float64[::1]))(float64[:, :, ::1], float64[:, ::1], '
      'float64[:, ::1])', cache=True)
def solver_system(thetas, current, goal):
    """Return Eq. 12 rearranged as ``A @ phi(H) = b`` (``solver.linear_system``).

    Rows ``theta_k - x2 theta_c`` (4 n, 12) and right-hand sides ``x2 - x1 +
    theta_k . phi(I) - x1 theta_c . phi(I)`` (4 n,), row ``4 i + 2 c + k`` of
    ``current[i, 2 c + k]``, for ``thetas`` (n, 2, 36), ``current``, ``goal`` (n, 4).
    """
    n = thetas.shape[0]
    A = np.empty((4 * n, 12))
    b = np.empty(4 * n)
    for i in range(n):
        for c in range(2):
            w1 = 0.0
            for m in range(12):
                w1 += thetas[i, c, 24 + m] * _PHI_I[m]
            for k in range(2):
                row = 4 * i + 2 * c + k
                x1, x2 = current[i, 2 * c + k], goal[i, 2 * c + k]
                u = 0.0
                for m in range(12):
                    A[row, m] = thetas[i, c, 12 * k + m] - x2 * thetas[i, c, 24 + m]
                    u += thetas[i, c, 12 * k + m] * _PHI_I[m]
                b[row] = x2 - x1 + u - x1 * w1
    return A, b


@njit('Tuple((float64[:, ::1], boolean))(float64[:, :, ::1], float64[:, ::1], float64[:, ::1], '
      'float64[::1], float64)', cache=True)
def solver_start(thetas, current, goal, row_weights, tolerance):
    """Return the rigid motion nearest to Eq. 12's linear least-squares solution, and whether.

    The system of :func:`solver_system` with its rows times ``row_weights``
    (4 n,), columns scaled to unit norm, solved by
    :func:`_jacobi_svd`; the rotation block of ``phi(H)`` is projected on
    SO(3) (:func:`_nearest_rotation`). False (and the identity) when a column
    is zero or the smallest singular value is at most ``tolerance`` times the
    largest (fewer than 4 non-coplanar targets).
    """
    n = thetas.shape[0]
    A, b = solver_system(thetas, current, goal)
    for i in range(4 * n):
        for j in range(12):
            A[i, j] *= row_weights[i]
        b[i] *= row_weights[i]
    scale = _column_norms(A)
    for j in range(12):
        if scale[j] == 0.0:
            return np.eye(4), False
    for i in range(4 * n):
        for j in range(12):
            A[i, j] /= scale[j]
    W, V = _jacobi_svd(A)
    s = _column_norms(W)
    if s.min() <= tolerance * s.max():
        return np.eye(4), False
    phi = np.zeros(12)
    for j in range(12):
        projection = 0.0
        for i in range(4 * n):
            projection += W[i, j] * b[i]
        projection /= s[j] * s[j]
        for m in range(12):
            phi[m] += V[m, j] * projection
    H = np.eye(4)
    M = np.empty((3, 3))
    for j in range(4):
        for i in range(3):
            if j < 3:
                M[i, j] = phi[3 * j + i] / scale[3 * j + i]
            else:
                H[i, 3] = phi[3 * j + i] / scale[3 * j + i]
    H[:3, :3] = _nearest_rotation(M)
    return H, True


@njit('Tuple((float64[:, ::1], float64, int64))(float64[:, :, ::1], float64[:, ::1], '
      'float64[:, ::1], float64[::1], int64, float64, int64, float64, float64, float64)',
      cache=True)
def solver_transform(thetas, current, goal, weights, loss, scale, max_iterations, tolerance,
                     restart_px, rank_tolerance):
    """Return ``solve_transform``'s motion (4, 4), its RMS and the image errors' rank.

    One compiled pass for checked inputs: the row weights ``sqrt(weights)``
    per coordinate, the rank of the weighted image errors at the identity
    (:func:`solver_image_rank`; below 6 the motion is the identity and the RMS
    NaN, for the caller to refuse), the linear start (:func:`solver_start`)
    and the refinement from it and the identity (:func:`solver_solve`).
    """
    n = thetas.shape[0]
    row_weights = np.empty(4 * n)
    for i in range(n):
        root = np.sqrt(weights[i])
        for k in range(4):
            row_weights[4 * i + k] = root
    rank = solver_image_rank(thetas, current, goal, row_weights, rank_tolerance)
    if rank < 6:
        return np.eye(4), np.nan, rank
    start, found = solver_start(thetas, current, goal, row_weights, rank_tolerance)
    H, rms = solver_solve(thetas, current, goal, row_weights, start, found, loss, scale,
                          max_iterations, tolerance, restart_px)
    return H, rms, rank


# --------------------------------------------------------- the bootstrap buffers (Sec. IV)
@njit('boolean[::1](int64[::1], float64[:, :, ::1], int64[::1], int64[::1], int64[::1], '
      'int64[::1], float64[:, ::1], float64[::1], int64, int64)', cache=True)
def collect_samples(rows, data, count, checked, starts, sample_index, samples, uniform,
                    min_samples, check_every):
    """Append samples to bootstrap buffers (a uniform reservoir once full); flag ready tiles.

    Parameters
    ----------
    rows : array of int64, shape (b,)
        Distinct buffer rows (of ``data``) of b tiles.
    data : array, shape (buffers, size, 16)
    count, checked : arrays of int64, shape (buffers,)
        Samples a buffer has received, and its count at its last conditioning check.
    starts : array of int64, shape (b + 1,)
        Tile n receives ``samples[sample_index[starts[n]:starts[n + 1]]]``.
    sample_index : array of int64
    samples : array, shape (m, 16)
    uniform : array, shape (len(sample_index),)
        Uniform numbers in [0, 1), one per received sample: a sample arriving
        at a full buffer that has received c replaces row ``floor(u (c + 1))``
        if that is below ``size`` (reservoir sampling: the buffer stays a
        uniform sample of everything the tile received).
    min_samples, check_every : int
        A tile is ready for a conditioning check when it holds ``min_samples``
        and received ``check_every`` samples since its last check.

    Returns
    -------
    ready : array of bool, shape (b,)
    """
    b = rows.shape[0]
    size = data.shape[1]
    ready = np.zeros(b, dtype=np.bool_)
    for n in range(b):
        q = rows[n]
        for j in range(starts[n], starts[n + 1]):
            if count[q] < size:
                target = count[q]
            else:
                target = min(np.int64(uniform[j] * (count[q] + 1)), count[q])
            if target < size:
                for r in range(samples.shape[1]):
                    data[q, target, r] = samples[sample_index[j], r]
            count[q] += 1
        if min(count[q], size) >= min_samples and count[q] - checked[q] >= check_every:
            checked[q] = count[q]
            ready[n] = True
    return ready


@njit(inline='always')
def _scale_columns(N, rhs, norms):
    """Scale normal equations ``N`` (p, p), ``rhs`` (p,) to unit columns; write ``norms`` (p,).

    A zero column keeps norm 1. Only N's upper triangle is read; N comes out
    exactly symmetric.
    """
    p = N.shape[0]
    for r in range(p):
        norms[r] = np.sqrt(N[r, r]) if N[r, r] > 0.0 else 1.0
    for r in range(p):
        rhs[r] /= norms[r]
        for c in range(r, p):
            N[r, c] /= norms[r] * norms[c]
            N[c, r] = N[r, c]


@njit('Tuple((float64[:, ::1], float64[:, :, ::1], float64[:, ::1]))(float64[:, :, ::1], '
      'float64[:, ::1])', cache=True, fastmath=_FASTMATH)
def scaled_normal_equations(A, b):
    """Return the column norms (B, p), ``As^T As`` (B, p, p) and ``As^T b`` (B, p) of ``As``.

    ``As`` is ``A`` (B, m, p) with its columns scaled to unit norm (a zero
    column keeps norm 1), as ``rls.batch_solution`` solves Eq. 13 with
    Eq. 15. The cross products are summed on the upper triangle, skipping
    zeros of ``A``, then scaled and mirrored.
    """
    B, m, p = A.shape
    norms = np.empty((B, p))
    normal = np.zeros((B, p, p))
    rhs = np.zeros((B, p))
    for t in range(B):
        N = normal[t]
        i = 0
        while i + 4 <= m:                           # 4 rows per pass
            for r in range(p):
                a0, a1, a2, a3 = A[t, i, r], A[t, i + 1, r], A[t, i + 2, r], A[t, i + 3, r]
                if a0 != 0.0 or a1 != 0.0 or a2 != 0.0 or a3 != 0.0:
                    rhs[t, r] += (a0 * b[t, i] + a1 * b[t, i + 1]) + (
                        a2 * b[t, i + 2] + a3 * b[t, i + 3])
                    for c in range(p):
                        N[r, c] += (a0 * A[t, i, c] + a1 * A[t, i + 1, c]) + (
                            a2 * A[t, i + 2, c] + a3 * A[t, i + 3, c])
            i += 4
        for i in range(i, m):
            for r in range(p):
                a = A[t, i, r]
                if a != 0.0:
                    rhs[t, r] += a * b[t, i]
                    for c in range(p):
                        N[r, c] += a * A[t, i, c]
        _scale_columns(N, rhs[t], norms[t])
    return norms, normal, rhs


@njit(inline='always')
def _cholesky(M, shift, L):
    """Write the lower Cholesky factor of ``M - shift I`` in L; False unless it is definite."""
    n = M.shape[0]
    for j in range(n):
        s = M[j, j] - shift
        for q in range(j):
            s -= L[j, q] * L[j, q]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = M[i, j]
            for q in range(j):
                t -= L[i, q] * L[j, q]
            L[i, j] = t / d
    return True


@njit(inline='always')
def _cholesky_inverse(L, Linv, out):
    """Write the upper triangle of ``(L L^T)^-1 = L^-T L^-1`` into ``out`` (L^-1 into Linv)."""
    p = L.shape[0]
    for c in range(p):                              # L^-1, column by column
        for r in range(p):
            Linv[r, c] = 0.0
        Linv[c, c] = 1.0 / L[c, c]
        for r in range(c + 1, p):
            s = 0.0
            for q in range(c, r):
                s -= L[r, q] * Linv[q, c]
            Linv[r, c] = s / L[r, r]
    for r in range(p):
        for c in range(r, p):
            s = 0.0
            for q in range(c, p):
                s += Linv[q, r] * Linv[q, c]
            out[r, c] = s


@njit(inline='always')
def _damped_step(normal, gradient, L, step):
    """Solve ``(N + 1e-12 trace(N) I) step = gradient`` by Cholesky; False if it fails."""
    p = normal.shape[0]
    trace = 0.0
    for a in range(p):
        trace += normal[a, a]
    for a in range(p):
        normal[a, a] += 1e-12 * trace
    if not _cholesky(normal, 0.0, L):               # J^T J + ridge: SPD unless degenerate
        return False
    for a in range(p):                              # L L^T step = gradient
        x = gradient[a]
        for q in range(a):
            x -= L[a, q] * step[q]
        step[a] = x / L[a, a]
    finite = True
    for a in range(p - 1, -1, -1):
        x = step[a]
        for q in range(a + 1, p):
            x -= L[q, a] * step[q]
        step[a] = x / L[a, a]
        finite = finite and np.isfinite(step[a])
    return finite


@njit(inline='always')
def _largest_eigenvalue_bounds(N, v, w):
    """Return ``(lower, upper)`` bounds of the largest eigenvalue of a symmetric PSD N.

    Lower: the largest diagonal entry and the Rayleigh quotients of the ones
    vector and of one power step from it; upper: the trace and the largest
    absolute row sum (Gershgorin).
    """
    n = N.shape[0]
    lower = 0.0
    trace = 0.0
    rows = 0.0
    for r in range(n):
        lower = max(lower, N[r, r])
        trace += N[r, r]
        total = 0.0
        s = 0.0
        for c in range(n):
            total += abs(N[r, c])
            s += N[r, c]
        rows = max(rows, total)
        v[r] = s                                    # N 1
    ones = 0.0
    for r in range(n):
        ones += v[r]
    lower = max(lower, ones / n)
    vv = 0.0
    vNv = 0.0
    for r in range(n):
        s = 0.0
        for c in range(n):
            s += N[r, c] * v[c]
        w[r] = s
        vv += v[r] * v[r]
        vNv += v[r] * s
    if vv > 0.0:
        lower = max(lower, vNv / vv)
    return lower, min(trace, rows)


@njit('Tuple((float64[:, ::1], float64[:, :, ::1], int64[::1]))(float64[:, ::1], '
      'float64[:, :, ::1], float64[:, ::1], float64)', cache=True)
def solve_scaled(norms, normal, rhs, rcond):
    """Solve the scaled normal equations of :func:`scaled_normal_equations` where conditioned.

    A problem is well conditioned when ``w_min > rcond^2 w_max`` (the
    extreme eigenvalues of its scaled normal matrix N). Decided by Cholesky
    factorisations: ``N - rcond^2 u I`` positive definite, with u an upper
    bound of ``w_max``, proves it; ``N - rcond^2 l I`` not positive
    definite, with l a lower bound, refutes it; in between the caller
    decides on the eigenvalues.

    Returns
    -------
    theta : array, shape (B, p)
        ``N^-1 rhs / norms`` (solutions of the unscaled problems).
    sigma : array, shape (B, p, p)
        ``N^-1 / (norms norms^T)``, i.e. ``(A^T A)^-1``.
    state : array of int64, shape (B,)
        1: well conditioned; 0: not (theta and sigma are not written);
        -1: undecided (solved if N is positive definite, else 0).
    """
    B, p = rhs.shape
    theta = np.empty((B, p))
    sigma = np.empty((B, p, p))
    state = np.zeros(B, dtype=np.int64)
    L = np.zeros((p, p))
    Linv = np.zeros((p, p))
    v = np.empty(p)
    w = np.empty(p)
    for t in range(B):
        N = normal[t]
        lower, upper = _largest_eigenvalue_bounds(N, v, w)
        if _cholesky(N, rcond * rcond * upper, L):
            state[t] = 1
        elif _cholesky(N, rcond * rcond * lower, L):
            state[t] = -1
        else:
            continue
        if not _cholesky(N, 0.0, L):
            state[t] = 0
            continue
        _cholesky_inverse(L, Linv, sigma[t])
        for r in range(p):
            x = 0.0
            for c in range(p):
                x += sigma[t, min(r, c), max(r, c)] * rhs[t, c]
            theta[t, r] = x / norms[t, r]
        for r in range(p):
            for c in range(r, p):
                sigma[t, r, c] /= norms[t, r] * norms[t, c]
                sigma[t, c, r] = sigma[t, r, c]
    return theta, sigma, state


@njit(inline='always')
def _ratio_evaluate(psi, samples, J, r, point):
    """Write the prediction rows J (2 m, 36), residuals r and points (m, 2); return min D."""
    low = np.inf
    for j in range(samples.shape[0]):
        D, x2, y2 = _ratio_prediction(psi, samples[j])
        _ratio_rows(samples[j], D, x2, y2, J, r, 2 * j)
        point[j, 0] = x2
        point[j, 1] = y2
        low = min(low, D)
    return low


@njit(inline='always', fastmath=_FASTMATH)
def _ratio_normal(U, r, point, m, G, v, normal, gradient):
    """Write ``J^T J`` (36, 36) and ``J^T r`` (36,) of m samples' rows of the depth-ratio form.

    Sample j's rows ``J[2 j], J[2 j + 1]`` are ``(u, 0, -x2 u)`` and
    ``(0, u, -y2 u)`` with ``u = U[j, :12]`` (``d / D`` for the prediction
    rows, ``d`` for ``visuomotor.ratio_regressor``'s) and ``point[j] = (x2, y2)``,
    so ``J^T J`` has the blocks ``S = sum u u^T`` (xx, yy), ``-sum x2 u u^T``
    (xc), ``-sum y2 u u^T`` (yc) and ``sum (x2^2 + y2^2) u u^T`` (cc), summed
    as the rows of ``G`` (12, 48) ``+= u_a (u, x2 u, y2 u, (x2^2 + y2^2) u)``.
    """
    for a in range(12):
        for c in range(48):
            G[a, c] = 0.0
    for a in range(36):
        gradient[a] = 0.0
    for j in range(m):
        x = 2 * j
        y = x + 1
        x2, y2 = point[j, 0], point[j, 1]
        q = x2 * x2 + y2 * y2
        for a in range(12):
            u = U[j, a]
            v[a] = u
            v[12 + a] = x2 * u
            v[24 + a] = y2 * u
            v[36 + a] = q * u
            gradient[a] += u * r[x]
            gradient[12 + a] += u * r[y]
            gradient[24 + a] -= (x2 * r[x] + y2 * r[y]) * u
        for a in range(12):
            u = v[a]
            for c in range(48):
                G[a, c] += u * v[c]
    for a in range(12):
        for c in range(12):
            normal[a, c] = G[a, c]
            normal[12 + a, 12 + c] = G[a, c]
            normal[a, 12 + c] = 0.0
            normal[12 + a, c] = 0.0
            normal[a, 24 + c] = -G[a, 12 + c]
            normal[24 + c, a] = -G[a, 12 + c]
            normal[12 + a, 24 + c] = -G[a, 24 + c]
            normal[24 + c, 12 + a] = -G[a, 24 + c]
            normal[24 + a, 24 + c] = G[a, 36 + c]


@njit(cache=True)
def _refine_tile(psi, samples, iterations, J, residual, point, work):
    """:func:`refine_ratio` for one tile: ``psi``, J, residual, points in place; (cost, depth)."""
    Jc, rc, point_c, normal, gradient, step, G, v, L = work
    m = samples.shape[0]
    low = _ratio_evaluate(psi, samples, J, residual, point)
    cost = np.sum(residual ** 2)
    candidate = np.empty_like(psi)
    for _ in range(iterations):
        _ratio_normal(J[0::2], residual, point, m, G, v, normal, gradient)
        if not _damped_step(normal, gradient, L, step):
            break
        for a in range(psi.shape[0]):
            candidate[a] = psi[a] + step[a]
        low_c = _ratio_evaluate(candidate, samples, Jc, rc, point_c)
        new = np.sum(rc ** 2)
        if not (np.isfinite(new) and new < cost):
            break
        psi[:] = candidate
        J[:] = Jc
        residual[:] = rc
        point[:] = point_c
        cost = new
        low = low_c
    return cost, low


@njit('Tuple((float64[:, ::1], float64[:, :, ::1], float64[:, ::1], float64[::1], '
      'float64[::1], float64[:, :, ::1]))(float64[:, ::1], float64[:, :, ::1], int64)', cache=True)
def refine_ratio(psi, samples, iterations):
    """Gauss-Newton on the depth-ratio prediction error of each tile (Sec. IV's bootstrap).

    ``bootstrap.refine_prediction_error`` documents the method: up to
    ``iterations`` steps ``(J^T J + 1e-12 trace(J^T J) I)^-1 J^T r`` (by
    Cholesky), a step kept only if it lowers the tile's squared error (a
    tile stops at its first refused step).

    Parameters
    ----------
    psi : array, shape (b, 36)
        Starting parameters.
    samples : array, shape (b, m, 16)
        ``phi, p1, p2`` of each tile's samples.
    iterations : int

    Returns
    -------
    psi : array, shape (b, 36)
    J : array, shape (b, 2 m, 36)
        The prediction rows at ``psi``.
    residual : array, shape (b, 2 m)
    cost : array, shape (b,)
        Squared prediction error at ``psi``.
    depth : array, shape (b,)
        The smallest depth ratio D of the tile's samples at ``psi``.
    points : array, shape (b, m, 2)
        The predicted points ``(x2, y2)`` of the samples at ``psi``.
    """
    b, m = samples.shape[:2]
    p = psi.shape[1]
    out = psi.copy()
    J = np.zeros((b, 2 * m, p))
    residual = np.empty((b, 2 * m))
    cost = np.empty(b)
    depth = np.empty(b)
    points = np.empty((b, m, 2))
    work = (np.zeros((2 * m, p)), np.empty(2 * m), np.empty((m, 2)),
            np.empty((p, p)), np.empty(p), np.empty(p), np.empty((12, 48)), np.empty(48),
            np.zeros((p, p)))
    for t in range(b):
        cost[t], depth[t] = _refine_tile(out[t], samples[t], iterations, J[t], residual[t],
                                         points[t], work)
    return out, J, residual, cost, depth, points


@njit('Tuple((float64[:, ::1], float64[:, :, ::1], float64[:, ::1]))(float64[:, :, ::1], '
      'float64[:, :, ::1], float64[:, ::1])', cache=True, fastmath=_FASTMATH)
def scaled_ratio_normal_equations(U, points, b):
    """:func:`scaled_normal_equations` of rows in the depth-ratio form, without forming them.

    Problem t's rows are ``A[2 j] = (u, 0, -x2 u)``, ``A[2 j + 1] = (0, u, -y2 u)``
    with ``u = U[t, j]`` (12,) and ``(x2, y2) = points[t, j]``, and its
    right-hand side ``b[t]`` (2 m,): the sums run on the 12 x 48 blocks of
    :func:`_ratio_normal` (a ninth of the dense products). Returns the column
    norms (B, 36), the scaled ``As^T As`` (B, 36, 36) and ``As^T b`` (B, 36),
    a zero column keeping norm 1.
    """
    B, m = U.shape[:2]
    p = 36
    norms = np.empty((B, p))
    normal = np.empty((B, p, p))
    rhs = np.empty((B, p))
    G = np.empty((12, 48))
    v = np.empty(48)
    for t in range(B):
        N = normal[t]
        _ratio_normal(U[t], b[t], points[t], m, G, v, N, rhs[t])
        _scale_columns(N, rhs[t], norms[t])
    return norms, normal, rhs


@njit('Tuple((int64[::1], int64[::1]))(int64[:, :, ::1], int64[::1], int64)', cache=True)
def identical_buffers(bits, rows, n):
    """Group buffers by their first n samples, bit for bit: return ``(first, inverse)``.

    Tiles of one state collect the same samples, so their bootstrap checks
    are one problem. ``bits`` is the buffers' data (buffers, size, 16) viewed
    as int64; ``rows`` (b,) the buffers. ``rows[first]`` (u,) are distinct
    sample sets, in order of first appearance; buffer ``rows[t]`` holds the
    set ``inverse[t]``. A fingerprint of the bits sorts out most pairs;
    equal fingerprints are compared in full.
    """
    b = rows.shape[0]
    marks = np.empty(b, dtype=np.int64)
    for t in range(b):
        h = np.int64(-3750763034362895579)          # FNV-1a over the 64-bit words
        for j in range(n):
            for r in range(bits.shape[2]):
                h = (h ^ bits[rows[t], j, r]) * np.int64(1099511628211)
        marks[t] = h
    first = np.empty(b, dtype=np.int64)
    inverse = np.empty(b, dtype=np.int64)
    u = 0
    for t in range(b):
        inverse[t] = -1
        for g in range(u):
            q = first[g]
            if marks[q] != marks[t]:
                continue
            same = True
            for j in range(n):
                for r in range(bits.shape[2]):
                    if bits[rows[q], j, r] != bits[rows[t], j, r]:
                        same = False
                        break
                if not same:
                    break
            if same:
                inverse[t] = g
                break
        if inverse[t] < 0:
            first[u] = t
            inverse[t] = u
            u += 1
    return first[:u].copy(), inverse


@njit('boolean[::1](float64[::1], int64[::1], float64[::1], int64[::1], int64[::1], '
      'int64[::1], float64[::1], float64, float64, int64)', cache=True)
def record_rows(noise, updates, fast, quiet, slots, live, square, fast_weight, threshold,
                cooldown):
    """Do the bank's book-keeping after an update (``rls.RLSBank.record``); return the alarms.

    Per slot of ``slots`` (b,, distinct): the mean squared innovation of
    its ``live`` rows enters the slow average ``noise`` (weight 0.02; the
    first one starts it), ``updates`` counts the rows; with ``threshold > 0``
    the fast average (weight ``fast_weight``, the slow one when no row was
    live) and the rows since the last alarm (``quiet``) decide the alarm
    (``quiet >= cooldown`` and ``fast > threshold * noise``), returned as a
    mask (b,). The arrays are the bank's (capacity,).
    """
    b = slots.shape[0]
    alarm = np.zeros(b, dtype=np.bool_)
    for n in range(b):
        s = slots[n]
        mean_square = square[n] / max(live[n], 1)
        if updates[s] == 0 and noise[s] == 0.0:
            noise[s] = mean_square
        else:
            noise[s] = 0.98 * noise[s] + 0.02 * mean_square
        updates[s] += live[n]
        if threshold > 0.0:
            value = mean_square if live[n] > 0 else fast[s]
            fast[s] = (1.0 - fast_weight) * fast[s] + fast_weight * value if fast[s] > 0.0 \
                else value
            quiet[s] += live[n]
            alarm[n] = quiet[s] >= cooldown and fast[s] > threshold * noise[s]
    return alarm
