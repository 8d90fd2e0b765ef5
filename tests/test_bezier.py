import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from oracles import bernstein_eval, dense_closest_distance, far_curve_distance, polyline_length
from vecsketch import bezier

# ----------------------------------------------------------------------------- strategies

coord = st.floats(-200.0, 200.0, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def curves(draw):
    """Cubic curves of every awkward kind: generic, coincident, collinear, cusps, loops, tiny."""
    kind = draw(st.sampled_from(["generic", "dot", "line", "uneven_line", "cusp", "loop", "tiny",
                                 "two_equal"]))  # fmt: skip
    p = [[draw(coord), draw(coord)] for _ in range(4)]
    if kind == "dot":
        p = [p[0]] * 4
    elif kind == "line":
        a, b = p[0], p[3]
        p = [[a[0] + (b[0] - a[0]) * k / 3, a[1] + (b[1] - a[1]) * k / 3] for k in range(4)]
    elif kind == "uneven_line":
        a, b = p[0], p[3]
        f = sorted(draw(st.floats(-0.5, 1.5)) for _ in range(2))
        p = [a, [a[0] + (b[0] - a[0]) * f[0], a[1] + (b[1] - a[1]) * f[0]],
             [a[0] + (b[0] - a[0]) * f[1], a[1] + (b[1] - a[1]) * f[1]], b]  # fmt: skip
    elif kind == "cusp":  # control polygon crossing itself symmetrically gives a cusp
        a = p[0]
        r = draw(st.floats(1.0, 80.0))
        p = [a, [a[0] + r, a[1] + r], [a[0] - r, a[1] + r], [a[0], a[1]]]
    elif kind == "loop":
        a = p[0]
        r = draw(st.floats(1.0, 80.0))
        p = [a, [a[0] + 2 * r, a[1] + r], [a[0] - 2 * r, a[1] + r], [a[0] + 0.3 * r, a[1]]]
    elif kind == "tiny":
        a = p[0]
        p = [[a[0] + draw(st.floats(-0.01, 0.01)), a[1] + draw(st.floats(-0.01, 0.01))]
             for _ in range(4)]  # fmt: skip
    elif kind == "two_equal":
        p[1] = p[0]
    return torch.tensor(p, dtype=torch.float64)


# ----------------------------------------------------------------------------- evaluation


def test_evaluate_matches_bernstein_definition():
    g = torch.Generator().manual_seed(1)
    P = torch.randn(7, 4, 2, generator=g, dtype=torch.float64) * 30
    t = torch.rand(7, 11, generator=g, dtype=torch.float64)
    got = bezier.evaluate(P, t)
    want = bernstein_eval(P[:, None], t)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    assert bezier.evaluate(P, 0.0).shape == (7, 2)
    torch.testing.assert_close(bezier.evaluate(P, 0.0), P[:, 0])
    torch.testing.assert_close(bezier.evaluate(P, 1.0), P[:, 3])


def test_bernstein_partition_of_unity_and_derivative():
    t = torch.linspace(0, 1, 101, dtype=torch.float64, requires_grad=True)
    b = bezier.bernstein(t)
    torch.testing.assert_close(b.sum(-1), torch.ones(101, dtype=torch.float64))
    (g,) = torch.autograd.grad(b[:, 2].sum(), t)
    torch.testing.assert_close(g, bezier.bernstein_derivative(t.detach())[:, 2])


@pytest.mark.parametrize("order", [1, 2, 3])
def test_derivatives_match_autograd(order):
    g = torch.Generator().manual_seed(2)
    P = torch.randn(3, 4, 2, generator=g, dtype=torch.float64) * 10
    t = torch.rand(3, 5, generator=g, dtype=torch.float64).requires_grad_()

    def nth(k):
        if k == 0:
            return bezier.evaluate(P, t)
        d = nth(k - 1)
        out = torch.stack(
            [torch.autograd.grad(d[..., c].sum(), t, create_graph=True)[0] for c in range(2)], -1
        )
        return out

    torch.testing.assert_close(bezier.derivative(P, t.detach(), order), nth(order).detach())


def test_power_coefficients_roundtrip():
    P = torch.randn(5, 4, 2, dtype=torch.float64)
    a, b, c, d = bezier.power_coefficients(P).unbind(-2)
    t = torch.rand(5, 1, dtype=torch.float64)
    torch.testing.assert_close(((a * t + b) * t + c) * t + d, bezier.evaluate(P, t)[:, 0])


# ----------------------------------------------------------------------------- bounds


@given(curves())
def test_bounding_box_is_tight(P):
    box = bezier.bounding_box(P)
    t = torch.linspace(0, 1, 20001, dtype=torch.float64)
    pts = bernstein_eval(P[None], t)
    lo, hi = pts.min(0).values, pts.max(0).values
    span = (hi - lo).abs().max().item() + 1.0
    assert (box[0] <= lo + 1e-9 * span).all() and (box[1] >= hi - 1e-9 * span).all()
    # tight: within the dense sampling's resolution
    assert (box[0] >= lo - 1e-3 * span).all() and (box[1] <= hi + 1e-3 * span).all()


def test_bounding_box_tighter_than_hull_and_differentiable():
    P = torch.tensor([[0.0, 0.0], [0.0, 4.0], [4.0, 4.0], [4.0, 0.0]], dtype=torch.float64)
    P.requires_grad_()
    box = bezier.bounding_box(P)
    torch.testing.assert_close(
        box.detach(), torch.tensor([[0.0, 0.0], [4.0, 3.0]], dtype=torch.float64)
    )
    # ymax = c_y(1/2) = (P0y + 3 P1y + 3 P2y + P3y) / 8
    (g,) = torch.autograd.grad(box[1, 1], P)
    torch.testing.assert_close(
        g[:, 1], torch.tensor([0.125, 0.375, 0.375, 0.125], dtype=torch.float64)
    )


# ----------------------------------------------------------------------------- length


@pytest.mark.parametrize(
    "P, exact",
    [
        ([[0, 0], [1, 0], [2, 0], [3, 0]], 3.0),
        ([[1, 1], [1, 1], [1, 1], [1, 1]], 0.0),
        ([[0, 0], [3, 4], [3, 4], [6, 8]], None),  # collinear, uneven speed: still 10
    ],
)
def test_arc_length_exact_cases(P, exact):
    P = torch.tensor(P, dtype=torch.float64)
    L = bezier.arc_length(P)
    want = exact if exact is not None else 10.0
    assert abs(L.item() - want) < 1e-9


def test_arc_length_matches_polyline_and_grad():
    g = torch.Generator().manual_seed(3)
    P = (torch.rand(4, 2, generator=g, dtype=torch.float64) * 50).requires_grad_()
    L = bezier.arc_length(P)
    assert abs(L.item() - polyline_length(P.detach()).item()) < 1e-6
    assert torch.autograd.gradcheck(lambda x: bezier.arc_length(x), (P,))


def test_arc_length_circle_quarter():
    # the classic cubic approximation of a quarter circle, radius 1: length ~ pi / 2 (to 2.7e-4)
    k = 0.5522847498
    P = torch.tensor([[1, 0], [1, k], [k, 1], [0, 1]], dtype=torch.float64)
    assert abs(bezier.arc_length(P).item() - math.pi / 2) < 5e-4


# ----------------------------------------------------------------------------- splitting


@given(curves(), st.floats(0.0, 1.0))
def test_split_pieces_trace_the_curve(P, t):
    left, right = bezier.split(P, t)
    u = torch.linspace(0, 1, 17, dtype=torch.float64)
    scale = P.abs().max().item() + 1.0
    torch.testing.assert_close(bezier.evaluate(left, u), bernstein_eval(P[None], u * t),
                               atol=1e-9 * scale, rtol=0)  # fmt: skip
    torch.testing.assert_close(bezier.evaluate(right, u), bernstein_eval(P[None], t + u * (1 - t)),
                               atol=1e-9 * scale, rtol=0)  # fmt: skip


def test_subcurve_matches_split():
    P = torch.randn(3, 4, 2, dtype=torch.float64) * 20
    sub = bezier.subcurve(P, torch.tensor([0.1, 0.3, 0.0], dtype=torch.float64), 0.7)
    u = torch.linspace(0, 1, 9, dtype=torch.float64)
    t0 = torch.tensor([0.1, 0.3, 0.0], dtype=torch.float64)[:, None]
    torch.testing.assert_close(
        bezier.evaluate(sub, u), bernstein_eval(P[:, None], t0 + u * (0.7 - t0))
    )


# ----------------------------------------------------------------------------- closest point


@given(curves(), st.lists(st.tuples(coord, coord), min_size=1, max_size=8))
def test_closest_point_matches_dense_oracle(P, qs):
    """The issue's target: no query worse than 1e-3 px (DiffVG: 8.6 px for 8 in 100k)."""
    q = torch.tensor(qs, dtype=torch.float64)
    res = bezier.closest_point(P.expand(len(qs), 4, 2), q)
    oracle = dense_closest_distance(P.expand(len(qs), 4, 2), q)
    assert torch.isfinite(res.distance).all()
    assert (res.distance - oracle).abs().max().item() < 1e-3
    # and the reported point is on the curve at t, at the reported distance
    torch.testing.assert_close(res.point, bernstein_eval(P[None], res.t), atol=1e-9, rtol=1e-9)
    torch.testing.assert_close((q - res.point).norm(dim=-1), res.distance, atol=1e-9, rtol=1e-9)


def test_closest_point_many_random_queries():
    """A bulk version of the oracle test over 3000 random (curve, query) pairs."""
    g = torch.Generator().manual_seed(4)
    n = 3000
    P = torch.rand(n, 4, 2, generator=g, dtype=torch.float64) * 100
    P[:300] = P[:300, :1].expand(-1, 4, -1)  # dots
    P[300:600, 2] = P[300:600, 1]  # doubled control point
    q = torch.rand(n, 2, generator=g, dtype=torch.float64) * 140 - 20
    res = bezier.closest_point(P, q)
    oracle = dense_closest_distance(P, q)
    err = (res.distance - oracle).abs()
    assert err.max().item() < 1e-3, f"{(err > 1e-3).sum()} queries off, worst {err.max():.3g} px"
    assert (res.distance <= oracle + 1e-9).all()  # never worse than the oracle either


def test_closest_point_gradient_is_the_envelope_formula():
    P = torch.tensor([[0.0, 0.0], [10.0, 20.0], [30.0, -5.0], [40.0, 10.0]], dtype=torch.float64)
    q = torch.tensor([22.0, 14.0], dtype=torch.float64)
    Pg = P.clone().requires_grad_()
    qg = q.clone().requires_grad_()
    r = bezier.closest_point(Pg, qg)
    gP, gq = torch.autograd.grad(r.distance, (Pg, qg))
    unit = (r.point - q).detach() / r.distance.detach()
    B = bezier.bernstein(r.t)
    torch.testing.assert_close(gP, B[:, None] * unit[None, :])
    torch.testing.assert_close(gq, -unit)
    # and it matches finite differences of the distance itself
    assert torch.autograd.gradcheck(lambda x, y: bezier.closest_point(x, y).distance, (Pg, qg))


def test_closest_point_on_curve_has_zero_distance_and_finite_grad():
    P = torch.tensor([[0.0, 0.0], [1.0, 2.0], [3.0, 2.0], [4.0, 0.0]], dtype=torch.float64,
                     requires_grad=True)  # fmt: skip
    q = bezier.evaluate(P.detach(), 0.3)
    r = bezier.closest_point(P, q)
    assert r.distance.item() < 1e-9
    (g,) = torch.autograd.grad(r.distance, P)
    assert torch.isfinite(g).all()


def test_closest_point_huge_and_tiny_coordinates_are_finite():
    for scale in (1e-6, 1e6):
        P = torch.rand(50, 4, 2, dtype=torch.float64) * scale
        q = torch.rand(50, 2, dtype=torch.float64) * scale
        r = bezier.closest_point(P, q)
        assert torch.isfinite(r.distance).all() and torch.isfinite(r.t).all()
        assert ((r.t >= 0) & (r.t <= 1)).all()
        oracle = dense_closest_distance(P, q)
        assert ((r.distance - oracle).abs() <= 1e-6 * scale).all()


@settings(max_examples=10)  # the oracle takes a second or two
@given(
    seed=st.integers(0, 10_000),
    exponent=st.floats(3.0, 300.0),
    far=st.sampled_from([(1,), (2,), (1, 2), (0,), (0, 1), (0, 1, 2)]),
)
def test_closest_point_with_far_control_points_matches_dense_sampling(seed, exponent, far):
    """Some control points 1e3..1e301 px from the others: the distance of points near the
    curve's near part (a parameter within 1e-15 of an end for 1e30, 1e-150 for 1e300) as dense
    float64 sampling gives it (the unsplit search saw only the end points once)."""
    g = torch.Generator().manual_seed(seed)
    P = 5 + torch.rand(4, 2, generator=g, dtype=torch.float64) * 10  # a ray from here: 5+ px
    angle = torch.rand(4, generator=g, dtype=torch.float64) * 2 * math.pi
    size = 10.0 ** (exponent + torch.rand(4, generator=g, dtype=torch.float64))
    for k in far:
        P[k] += size[k] * torch.stack((angle[k].cos(), angle[k].sin()))
    q = torch.rand(150, 2, generator=g, dtype=torch.float64) * 20
    truth = far_curve_distance(P, q, 4.0, (0.0, 0.0, 20.0, 20.0))
    got = bezier.closest_point(P, q)
    near = truth < 4.0
    assert near.sum() > 5
    torch.testing.assert_close(got.distance[near], truth[near], atol=1e-6, rtol=0)
    # the point is on the curve at that distance, and t is where it lies (to t's rounding)
    torch.testing.assert_close((got.point - q).norm(dim=-1), got.distance, atol=1e-9, rtol=0)
    assert ((got.t >= 0) & (got.t <= 1)).all()


def test_closest_point_float32_and_broadcasting():
    P = torch.rand(3, 1, 4, 2) * 50
    q = torch.rand(1, 5, 2) * 50
    r = bezier.closest_point(P, q)
    assert r.distance.shape == (3, 5) and r.distance.dtype == torch.float32
    r64 = bezier.closest_point(P.double(), q.double())
    torch.testing.assert_close(r.distance.double(), r64.distance, atol=1e-4, rtol=0)


@pytest.mark.parametrize(
    "call, match",
    [
        (
            lambda: bezier.evaluate(torch.zeros(3, 2), 0.5),
            r"points must have shape \(\.\.\., 4, 2\)",
        ),
        (lambda: bezier.evaluate(torch.zeros(4, 2, dtype=torch.int64), 0.5), "float32 or float64"),
        (lambda: bezier.closest_point(torch.zeros(4, 2), torch.zeros(3)), "query must have shape"),
        (lambda: bezier.closest_point(torch.full((4, 2), math.nan), torch.zeros(2)), "finite"),
        (
            lambda: bezier.closest_point(torch.zeros(4, 2), torch.zeros(2, dtype=torch.float64)),
            "dtype",
        ),
        (lambda: bezier.derivative(torch.zeros(4, 2), 0.5, order=4), "order"),
        (lambda: bezier.evaluate([[0, 0]] * 4, 0.5), "torch.Tensor"),
    ],
)
def test_bad_input_is_a_clear_error(call, match):
    with pytest.raises((ValueError, TypeError), match=match):
        call()
