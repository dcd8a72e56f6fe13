"""Explicit SIMD for the batched backward pass (:mod:`._multisolve`): LLVM vector
operations emitted through numba intrinsics, eight right-hand sides at a time.

numba leaves LLVM's SLP vectorizer off (``NUMBA_SLP_VECTORIZE=0``, since it
miscompiled: numba/numba#8852), so the eight independent per-column operations of a
batch's row stay scalar code, whose cost was most of the pass (a 512² batch of 8:
59 ms, of which the row gathers, scalings, stores and the eight-lane dot products,
not the factor's reading).  These intrinsics do the same operations on two 4-wide
vectors, lane for lane: the same multiplies and adds in the same order (no FMA, no
reassociation), the same comparisons, powers of two built exactly, so every value
is bit for bit the scalar code's (tested against it, and the batched fields against
the stored ones).

The arrays are the pass's C-contiguous (positions or rows, R) work arrays, row
``t`` of right-hand side ``r`` at flat index ``t * R + r``; each intrinsic handles
the eight right-hand sides ``g..g+7`` and checks its argument types when compiled
(dtype and C layout), not its indices.

numba's on-disk cache is keyed on the caller's source file: a change here needs its
callers' module touched (or the cache cleared) to take effect."""

from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["gather8", "gather8_rows", "put8", "ratio4", "scale8", "solve_col8", "u8"]

_I64 = ir.IntType(64)
_VD = ir.VectorType(ir.DoubleType(), 4)
_VI = ir.VectorType(_I64, 4)


def _is(t, dtype) -> bool:
    return isinstance(t, types.Array) and t.layout == "C" and t.dtype == dtype


def _is_int(t) -> bool:
    return isinstance(t, types.Integer)


def _i64(context, builder, v, t):
    return context.cast(builder, v, t, types.int64)


def _data(context, builder, t, v):
    return context.make_array(t)(context, builder, v).data


def _vptr(builder, p, off, vt=_VD):
    """A pointer to the 4-vector at element ``off`` of ``p``."""
    return builder.bitcast(builder.gep(p, [off]), vt.as_pointer())


def _splat(builder, x, vt=_VD):
    """``x`` in all four lanes of a vector of type ``vt`` (doubles, or ``_VI``)."""
    v = builder.insert_element(ir.Constant(vt, ir.Undefined), x, ir.Constant(ir.IntType(32), 0))
    return builder.shuffle_vector(v, ir.Constant(vt, ir.Undefined),
                                  ir.Constant(ir.VectorType(ir.IntType(32), 4), [0, 0, 0, 0]))


def _lane(builder, vec, i):
    return builder.extract_element(vec, ir.Constant(ir.IntType(32), i))


def _gather_codegen(indexed: bool):
    def codegen(context, builder, signature, args):
        at = signature.args
        XMp, XEp = _data(context, builder, at[0], args[0]), _data(context, builder, at[1], args[1])
        Mp, Ep = _data(context, builder, at[7], args[7]), _data(context, builder, at[8], args[8])
        Emp = _data(context, builder, at[10], args[10])
        ioff, n, R, g, ooff, eg = (_i64(context, builder, args[i], at[i]) for i in (3, 4, 5, 6, 9, 11))
        zero = ir.Constant(_VD, [0.0] * 4)
        emax = [cgutils.alloca_once_value(builder, builder.load(_vptr(builder, Emp, builder.add(eg, _I64(h)), _VI),
                                                                align=8))
                for h in (0, 4)]
        idx = _data(context, builder, at[2], args[2]) if indexed else None
        with cgutils.for_range(builder, n) as loop:
            t = loop.index
            if indexed:
                q = builder.load(builder.gep(idx, [builder.add(ioff, t)]))
                q = context.cast(builder, q, at[2].dtype, types.int64)
            else:
                q = builder.add(ioff, t)
            src = builder.add(builder.mul(q, R), g)
            dst = builder.add(builder.mul(builder.add(ooff, t), R), g)
            for hh, h in enumerate((0, 4)):
                mm = builder.load(_vptr(builder, XMp, builder.add(src, _I64(h))), align=8)
                ee = builder.load(_vptr(builder, XEp, builder.add(src, _I64(h)), _VI), align=8)
                builder.store(mm, _vptr(builder, Mp, builder.add(dst, _I64(h))), align=8)
                builder.store(ee, _vptr(builder, Ep, builder.add(dst, _I64(h)), _VI), align=8)
                cur = builder.load(emax[hh])
                # the scalar code's `mm != 0.0 and ee > E[r]` (!= is true for NaN)
                take = builder.and_(builder.fcmp_unordered("!=", mm, zero), builder.icmp_signed(">", ee, cur))
                builder.store(builder.select(take, ee, cur), emax[hh])
        for hh, h in enumerate((0, 4)):
            builder.store(builder.load(emax[hh]), _vptr(builder, Emp, builder.add(eg, _I64(h)), _VI), align=8)
        return context.get_dummy_value()

    return codegen


def _gather_sig(XM, XE, idx, ioff, n, R, g, M, E, ooff, Emax, eg):
    if not (_is(XM, types.float64) and _is(XE, types.int64) and _is(M, types.float64) and _is(E, types.int64)
            and _is(Emax, types.int64) and isinstance(idx, types.Array) and _is_int(idx.dtype)
            and all(_is_int(x) for x in (ioff, n, R, g, ooff, eg))):
        return None
    return types.void(XM, XE, idx, ioff, n, R, g, M, E, ooff, Emax, eg)


@intrinsic
def gather8(typingctx, XM, XE, idx, ioff, n, R, g, M, E, ooff, Emax, eg):  # noqa: ARG001 (numba's signature)
    """For t < n and r = g..g+7: row ``q = idx[ioff + t]`` of XM (float64) and XE (int64)
    into row ``ooff + t`` of M and E, and ``Emax[eg + r - g]`` raised to ``XE[q, r]``
    where ``XM[q, r] != 0`` (a front's ring rows and its largest input exponents)."""
    sig = _gather_sig(XM, XE, idx, ioff, n, R, g, M, E, ooff, Emax, eg)
    return (sig, _gather_codegen(True)) if sig is not None else None


@intrinsic
def gather8_rows(typingctx, XM, XE, idx, p0, n, R, g, M, E, ooff, Emax, eg):  # noqa: ARG001
    """:func:`gather8` of the consecutive rows ``q = p0 + t`` (a front's pivots; idx is
    not read)."""
    sig = _gather_sig(XM, XE, idx, p0, n, R, g, M, E, ooff, Emax, eg)
    return (sig, _gather_codegen(False)) if sig is not None else None


@intrinsic
def scale8(typingctx, M, E, n, R, g, Emax, eg, Y):  # noqa: ARG001
    """For t < n and r = g..g+7: ``Y[t, r] = M[t, r] * 2**-d``, ``d = Emax[eg + r - g] -
    E[t, r]``, where d <= 1100, else 0.0: the scalar code's ``M * _P2N[d]``.  The power
    of two is built from its bits (normal to d = 1022, subnormal to 1074, zero past),
    so it is the table's value and the product has the same one rounding; d < 0 (which
    only a zero M has) gives a zero factor, as the table's entry does times zero."""
    if not (_is(M, types.float64) and _is(E, types.int64) and _is(Emax, types.int64) and _is(Y, types.float64)
            and all(_is_int(x) for x in (n, R, g, eg))):
        return None
    sig = types.void(M, E, n, R, g, Emax, eg, Y)

    def codegen(context, builder, signature, args):
        at = signature.args
        Mp, Ep = _data(context, builder, at[0], args[0]), _data(context, builder, at[1], args[1])
        Emp, Yp = _data(context, builder, at[5], args[5]), _data(context, builder, at[7], args[7])
        n, R, g, eg = (_i64(context, builder, args[i], at[i]) for i in (2, 3, 4, 6))

        def const(v):
            return ir.Constant(_VI, [v] * 4)

        em = [builder.load(_vptr(builder, Emp, builder.add(eg, _I64(h)), _VI), align=8) for h in (0, 4)]
        with cgutils.for_range(builder, n) as loop:
            off = builder.add(builder.mul(loop.index, R), g)
            for hh, h in enumerate((0, 4)):
                o = builder.add(off, _I64(h))
                mm = builder.load(_vptr(builder, Mp, o), align=8)
                d = builder.sub(em[hh], builder.load(_vptr(builder, Ep, o, _VI), align=8))
                # out-of-range shifts give poison, but only in lanes the selects drop
                normal = builder.shl(builder.sub(const(1023), d), const(52))
                subnormal = builder.shl(const(1), builder.sub(const(1074), d))
                bits = builder.select(builder.icmp_signed("<=", d, const(1022)), normal,
                                      builder.select(builder.icmp_signed("<=", d, const(1074)), subnormal, const(0)))
                bits = builder.select(builder.icmp_signed("<", d, const(0)), const(0), bits)
                y = builder.fmul(mm, builder.bitcast(bits, _VD))
                y = builder.select(builder.icmp_signed(">", d, const(1100)), ir.Constant(_VD, [0.0] * 4), y)
                builder.store(y, _vptr(builder, Yp, o), align=8)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def solve_col8(typingctx, Lx, base, c, k, b, yP, yR, R, g, safe):  # noqa: ARG001
    """Column c of a plain front's ``L^T y = z`` (k pivots, b ring entries, the front's
    block at ``Lx[base:]``) for r = g..g+7: ``s = sum_{i=c+1}^{k-1} Lx[base + i] yP[i, r]
    + sum_{t<b} Lx[base + k + t] yR[t, r]``, each lane's terms in that order from 0.0
    (a multiply, then an add), then ``yP[c, r] = (yP[c, r] - s) / Lx[base + c]``.
    Returns the bit mask (bit r - g) of the lanes whose new value is not ``>= safe``."""
    if not (_is(Lx, types.float64) and _is(yP, types.float64) and _is(yR, types.float64)
            and all(_is_int(x) for x in (base, c, k, b, R, g)) and isinstance(safe, types.Float)):
        return None
    sig = types.int64(Lx, base, c, k, b, yP, yR, R, g, safe)

    def codegen(context, builder, signature, args):
        at = signature.args
        Lp = _data(context, builder, at[0], args[0])
        Pp, Qp = _data(context, builder, at[5], args[5]), _data(context, builder, at[6], args[6])
        base, c, k, b, R, g = (_i64(context, builder, args[i], at[i]) for i in (1, 2, 3, 4, 7, 8))
        safe = context.cast(builder, args[9], at[9], types.float64)
        acc = [cgutils.alloca_once_value(builder, ir.Constant(_VD, [0.0] * 4)) for _ in range(2)]

        def terms(Yp, loff, yoff, n):
            with cgutils.for_range(builder, n) as loop:
                j = loop.index
                lv = _splat(builder, builder.load(builder.gep(Lp, [builder.add(loff, j)])))
                yo = builder.add(yoff, builder.mul(j, R))
                for h in range(2):
                    y = builder.load(_vptr(builder, Yp, builder.add(yo, _I64(4 * h))), align=8)
                    builder.store(builder.fadd(builder.load(acc[h]), builder.fmul(lv, y)), acc[h])

        c1 = builder.add(c, _I64(1))
        terms(Pp, builder.add(base, c1), builder.add(builder.mul(c1, R), g), builder.sub(k, c1))
        terms(Qp, builder.add(base, k), g, b)
        dg = _splat(builder, builder.load(builder.gep(Lp, [builder.add(base, c)])))
        sv = _splat(builder, safe)
        yc = builder.add(builder.mul(c, R), g)
        mask = _I64(0)
        for h in range(2):
            p = _vptr(builder, Pp, builder.add(yc, _I64(4 * h)))
            v = builder.fdiv(builder.fsub(builder.load(p, align=8), builder.load(acc[h])), dg)
            builder.store(v, p, align=8)
            bad = builder.not_(builder.fcmp_ordered(">=", v, sv))  # `not v >= safe`: NaN is bad
            for lane in range(4):
                bit = builder.zext(_lane(builder, bad, lane), _I64)
                mask = builder.or_(mask, builder.shl(bit, _I64(4 * h + lane)))
        return mask

    return sig, codegen


@intrinsic
def put8(typingctx, XM, XE, q, R, g, yP, t, E, lo, hi):  # noqa: ARG001
    """``XM[q, r] = yP[t, r]`` and ``XE[q, r] = E[r]`` for r = g..g+7 if all eight values
    are within [lo, hi] (then each is what the scalar store keeps as it is): returns 1;
    otherwise stores nothing and returns 0."""
    if not (_is(XM, types.float64) and _is(XE, types.int64) and _is(yP, types.float64) and _is(E, types.int64)
            and all(_is_int(x) for x in (q, R, g, t)) and isinstance(lo, types.Float) and isinstance(hi, types.Float)):
        return None
    sig = types.int64(XM, XE, q, R, g, yP, t, E, lo, hi)

    def codegen(context, builder, signature, args):
        at = signature.args
        XMp, XEp = _data(context, builder, at[0], args[0]), _data(context, builder, at[1], args[1])
        Pp, Ep = _data(context, builder, at[5], args[5]), _data(context, builder, at[7], args[7])
        q, R, g, t = (_i64(context, builder, args[i], at[i]) for i in (2, 3, 4, 6))
        lo = _splat(builder, context.cast(builder, args[8], at[8], types.float64))
        hi = _splat(builder, context.cast(builder, args[9], at[9], types.float64))
        src = builder.add(builder.mul(t, R), g)
        dst = builder.add(builder.mul(q, R), g)
        vs = [builder.load(_vptr(builder, Pp, builder.add(src, _I64(4 * h))), align=8) for h in range(2)]
        both = builder.and_(*[builder.and_(builder.fcmp_ordered(">=", v, lo), builder.fcmp_ordered("<=", v, hi))
                              for v in vs])
        allin = _lane(builder, both, 0)
        for lane in range(1, 4):
            allin = builder.and_(allin, _lane(builder, both, lane))
        with builder.if_then(allin, likely=True):
            for h in range(2):
                builder.store(vs[h], _vptr(builder, XMp, builder.add(dst, _I64(4 * h))), align=8)
                ev = builder.load(_vptr(builder, Ep, builder.add(g, _I64(4 * h)), _VI), align=8)
                builder.store(ev, _vptr(builder, XEp, builder.add(dst, _I64(4 * h)), _VI), align=8)
        return builder.zext(allin, _I64)

    return sig, codegen


def _pow2(builder, e):
    """``2.0**e`` of a <4 x i64> e in [-1100, 1023], from its bits: normal from -1022,
    subnormal to -1074, 0.0 below (the ``_P2N`` table's values); poison-free lanes only
    where e is in range (the callers select the others away)."""
    def const(v):
        return ir.Constant(_VI, [v] * 4)

    normal = builder.shl(builder.add(const(1023), e), const(52))
    subnormal = builder.shl(const(1), builder.add(const(1074), e))
    bits = builder.select(builder.icmp_signed(">=", e, const(-1022)), normal,
                          builder.select(builder.icmp_signed(">=", e, const(-1074)), subnormal, const(0)))
    return builder.bitcast(bits, _VD)


@intrinsic
def u8(typingctx, XM, XE, k, R, g, mg, eg, UP, P, qk):  # noqa: ARG001
    """The outputs' u of right-hand sides r = g..g+7 at position k (g a multiple of 8):
    ``UP.flat[((r >> 2) * P + qk) * 4 + (r & 3)] = _u_of(XM[k, r], XE[k, r], mg[r], eg[r])``,
    that is ``(m / mg) * 2**(xe - eg)`` (0 where m is 0 or the exponent below -1099),
    the power of two exact, so the same one rounding as ``ldexp`` and the table.
    Returns 0 (after storing) if some lane's exponent is above 1023, where the caller
    must use the scalar code (1 otherwise)."""
    if not (_is(XM, types.float64) and _is(XE, types.int64) and _is(mg, types.float64) and _is(eg, types.int64)
            and _is(UP, types.float64) and all(_is_int(x) for x in (k, R, g, P, qk))):
        return None
    sig = types.int64(XM, XE, k, R, g, mg, eg, UP, P, qk)

    def codegen(context, builder, signature, args):
        at = signature.args
        XMp, XEp = _data(context, builder, at[0], args[0]), _data(context, builder, at[1], args[1])
        mgp, egp = _data(context, builder, at[5], args[5]), _data(context, builder, at[6], args[6])
        UPp = _data(context, builder, at[7], args[7])
        k, R, g, P, qk = (_i64(context, builder, args[i], at[i]) for i in (2, 3, 4, 8, 9))
        zero = ir.Constant(_VD, [0.0] * 4)
        ok = ir.Constant(ir.IntType(1), 1)
        for h in range(2):
            src = builder.add(builder.add(builder.mul(k, R), g), _I64(4 * h))
            m = builder.load(_vptr(builder, XMp, src), align=8)
            xe = builder.load(_vptr(builder, XEp, src, _VI), align=8)
            gi = builder.add(g, _I64(4 * h))
            e = builder.sub(xe, builder.load(_vptr(builder, egp, gi, _VI), align=8))
            x = builder.fdiv(m, builder.load(_vptr(builder, mgp, gi), align=8))
            u = builder.fmul(x, _pow2(builder, e))
            drop = builder.or_(builder.fcmp_ordered("==", m, zero),
                               builder.icmp_signed("<=", e, ir.Constant(_VI, [-1100] * 4)))
            u = builder.select(drop, zero, u)
            high = builder.icmp_signed(">", e, ir.Constant(_VI, [1023] * 4))
            for lane in range(4):
                ok = builder.and_(ok, builder.not_(_lane(builder, high, lane)))
            grp = builder.add(builder.ashr(g, _I64(2)), _I64(h))
            dst = builder.mul(builder.add(builder.mul(grp, P), qk), _I64(4))
            builder.store(u, _vptr(builder, UPp, dst), align=8)
        return builder.zext(ok, _I64)

    return sig, codegen


@intrinsic
def ratio4(typingctx, U, i, W2, mv, dl, ws, wd, gp, goff, nact, acc):  # noqa: ARG001
    """One free cell of the batched certificates for four interleaved columns
    (``U[i, 0..3]``, the padded grid flat with row length W2): each lane's neighbour sum
    ``s = ws (b0 U[i-W2] + b1 U[i+1] + b2 U[i+W2] + b3 U[i-1]) + wd (b4 U[i-W2+1] +
    b5 U[i+W2+1] + b6 U[i+W2-1] + b7 U[i-W2-1])`` (b the move bits of mv) and
    ``u = U[i] * dl``, in that order, then the lane's ratio, branch-free: s / u where
    both are above 1e-290 and the lane is counted (lane < nact, i not its goal
    ``gp[goff + lane]``), else 1 (which leaves both extremes); ``acc[0..3]`` raised and
    ``acc[4..7]`` lowered to it as numba's max and min do.  Returns how many lanes were
    taken: plain, or u and s both 0 (another component), or not counted; the others
    are the caller's lane-by-lane pass (:func:`._multisolve._residual_many`)."""
    if not (_is(U, types.float64) and _is(gp, types.int64) and _is(acc, types.float64)
            and all(_is_int(x) for x in (i, W2, mv, goff, nact))
            and all(isinstance(x, types.Float) for x in (dl, ws, wd))):
        return None
    sig = types.int64(U, i, W2, mv, dl, ws, wd, gp, goff, nact, acc)

    def codegen(context, builder, signature, args):
        at = signature.args
        Up, gpp, accp = (_data(context, builder, at[j], args[j]) for j in (0, 7, 10))
        i, W2, mv, goff, nact = (_i64(context, builder, args[j], at[j]) for j in (1, 2, 3, 8, 9))
        dl, ws, wd = (_splat(builder, context.cast(builder, args[j], at[j], types.float64)) for j in (4, 5, 6))

        def cell(off):
            return builder.load(_vptr(builder, Up, builder.mul(builder.add(i, off), _I64(4))), align=8)

        def bit(j):
            b = builder.and_(builder.lshr(mv, _I64(j)), _I64(1))
            return _splat(builder, builder.sitofp(b, ir.DoubleType()))

        one = _I64(1)
        nW2 = builder.neg(W2)
        f = builder.fmul
        a = builder.fadd
        s1 = a(a(a(f(bit(0), cell(nW2)), f(bit(1), cell(one))), f(bit(2), cell(W2))), f(bit(3), cell(builder.neg(one))))
        s2 = a(a(a(f(bit(4), cell(builder.add(nW2, one))), f(bit(5), cell(builder.add(W2, one)))),
                 f(bit(6), cell(builder.sub(W2, one)))), f(bit(7), cell(builder.sub(nW2, one))))
        s = a(f(ws, s1), f(wd, s2))
        ui = f(cell(_I64(0)), dl)
        lanes = ir.Constant(_VI, [0, 1, 2, 3])
        nactv, iv = _splat(builder, nact, _VI), _splat(builder, i, _VI)
        gv = builder.load(_vptr(builder, gpp, goff, _VI), align=8)
        counted = builder.and_(builder.icmp_signed("<", lanes, nactv), builder.icmp_signed("!=", iv, gv))
        tiny = _splat(builder, ir.Constant(ir.DoubleType(), 1e-290))
        zero = ir.Constant(_VD, [0.0] * 4)
        onev = ir.Constant(_VD, [1.0] * 4)
        plain = builder.and_(builder.and_(builder.fcmp_ordered(">", ui, tiny), builder.fcmp_ordered(">", s, tiny)),
                             counted)
        both0 = builder.and_(builder.fcmp_ordered("==", ui, zero), builder.fcmp_ordered("==", s, zero))
        q = builder.fdiv(builder.select(plain, s, onev), builder.select(plain, ui, onev))
        xp, np_ = _vptr(builder, accp, _I64(0)), _vptr(builder, accp, _I64(4))
        x, n = builder.load(xp, align=8), builder.load(np_, align=8)
        builder.store(builder.select(builder.fcmp_ordered(">", q, x), q, x), xp, align=8)
        builder.store(builder.select(builder.fcmp_ordered("<", q, n), q, n), np_, align=8)
        taken = builder.or_(builder.or_(plain, both0), builder.not_(counted))
        cnt = _I64(0)
        for lane in range(4):
            cnt = builder.add(cnt, builder.zext(_lane(builder, taken, lane), _I64))
        return cnt

    return sig, codegen
