"""Tests of planner._trajectory_kernels, the compiled twin of a trajectory's single-time samples, against the
numpy reference of each piece (``evaluate_one_reference``).

The kernels sum their small products in index order where numpy's BLAS rounds its own way, so the samples
agree to rounding (a few 1e-16 relative), not bit for bit; the time scaling and the keypoints are exact."""

from __future__ import annotations

import copy
import pickle
import zlib

import numpy as np
import pytest

import planner.trajectory as trajectory_module
from planner import _trajectory_kernels as kernels  # no skip: an install that did not build them must fail here
from planner import Trajectory
from planner.trajectory import NATIVE_AVAILABLE, _InterpPiece, _SplinePiece

from .helpers import pose_from


def assert_close(got: tuple, want: tuple, what: str) -> None:
    for name, a, b in zip(("X", "twist", "accel"), got, want):
        assert a.shape == b.shape and a.dtype == b.dtype == np.float64, (what, name)
        scale = 1.0 + np.abs(b).max()
        assert np.abs(a - b).max() <= 4e-15 * scale, (what, name, np.abs(a - b).max())


def random_plan(rng: np.random.Generator, mode: str, scaling: str, replanned: bool) -> Trajectory:
    poses = [pose_from(rng.uniform(-1, 1, 3), rng.uniform(-2.5, 2.5, 3)) for _ in range(4)]
    traj = Trajectory.from_keypoints([0.0, 0.7, 1.9, 2.5], poses, mode=mode, scaling=scaling)
    if replanned:  # a plan that starts in motion: a Hermite blend or a smooth run with a start velocity
        traj = traj.replan(0.3, [0.9, 1.9, 2.5], poses[1:], mode=mode, scaling=scaling)
    return traj


def test_kernels_are_built_and_used_by_default() -> None:
    assert NATIVE_AVAILABLE, "planner/_trajectory_kernels.pyx is not built: run `pip install -e .`"
    rng = np.random.default_rng(0)
    for mode in ("decoupled", "screw", "smooth"):
        traj = random_plan(rng, mode, "cubic", False)
        assert all(p._kernel is not None for p in traj._pieces), mode
    two = Trajectory.from_keypoints([0.0, 1.0], [np.eye(4), pose_from(np.ones(3), np.zeros(3))], mode="smooth")
    assert isinstance(two._pieces[0], _SplinePiece) and two._pieces[0]._kernel is None  # the SO(3) Hermite: numpy


@pytest.mark.parametrize("mode", ["decoupled", "screw", "smooth"])
@pytest.mark.parametrize("scaling", ["cubic", "quintic"])
@pytest.mark.parametrize("replanned", [False, True])
def test_kernel_samples_are_the_reference_to_rounding(mode: str, scaling: str, replanned: bool) -> None:
    rng = np.random.default_rng(zlib.crc32(f"{mode} {scaling} {replanned}".encode()))  # a seed per case
    for _ in range(3):
        traj = random_plan(rng, mode, scaling, replanned)
        times = np.concatenate([rng.uniform(-0.3, 2.8, 150), traj.times])
        for t in times.tolist():
            for piece in traj._pieces:
                got, want = piece.evaluate_one(t), piece.evaluate_one_reference(t)
                assert_close(got, want, f"{type(piece).__name__} at {t}")
                if isinstance(piece, _InterpPiece) and t in (piece.t0, piece.t1):  # the keypoints, exactly
                    assert np.array_equal(got[0], want[0])


def test_a_spline_through_near_half_turns_takes_the_rate_term_branch_as_the_reference() -> None:
    """Keypoints nearly a half turn apart put the spline's rotation vector past Hlog3's range (and a still
    orientation puts it near zero): both branches of the body acceleration agree with the reference."""
    X0 = np.eye(4)
    X1 = pose_from(np.array([0.0, 0.0, 3.1]), np.zeros(3))
    X2 = pose_from(np.array([0.0, 0.0, 6.2]), np.array([0.1, 0.0, 0.0]))
    traj = Trajectory.from_keypoints([0.0, 1.0, 2.0, 3.0], [X0, X1, X2, X2], mode="smooth")
    piece = traj._pieces[0]
    angles = []
    for t in np.linspace(0.0, 3.0, 301).tolist():
        assert_close(piece.evaluate_one(t), piece.evaluate_one_reference(t), f"t={t}")
        r = trajectory_module._ppoly_eval_one(piece._rc, piece._rx_list, t)[0]
        angles.append(float(np.linalg.norm(r)))
    assert max(angles) > trajectory_module._HLOG3_MAX_ANGLE and min(angles) < trajectory_module._HLOG3_MIN_ANGLE


@pytest.mark.parametrize("mode", ["decoupled", "screw", "smooth"])
def test_trajectories_with_kernels_copy_and_pickle(mode: str) -> None:
    """The simulation keeps a pristine deep copy of its controller, and sweeps send work to other processes: the
    copies sample the same, and their shared samples stay read-only."""
    traj = random_plan(np.random.default_rng(3), mode, "cubic", True)
    traj.sample_shared(0.95)  # a kept sample, read-only, that the copies must not carry over as writeable
    for other in (copy.deepcopy(traj), pickle.loads(pickle.dumps(traj))):
        for t in (0.1, 0.95, 2.2):
            for a, b in zip(other.sample(t), traj.sample(t)):
                assert np.array_equal(a, b)
            assert not any(a.flags.writeable for a in other.sample_shared(t))


def test_kernels_refuse_what_they_cannot_evaluate() -> None:
    seg = Trajectory.from_keypoints([0.0, 1.0], [np.eye(4), pose_from(np.ones(3), np.zeros(3))])._pieces[0].segment
    with pytest.raises(ValueError, match="unknown time scaling"):
        kernels.InterpKernel(0.0, 1.0, "septic", kernels.SegmentKernel(seg))
    for t0, t1 in ((1.0, 1.0), (1.0, 0.5), (0.0, np.inf)):
        with pytest.raises(ValueError, match="t1 > t0"):
            kernels.InterpKernel(t0, t1, "cubic", kernels.SegmentKernel(seg))
    interp = kernels.InterpKernel(0.0, 1.0, "cubic", kernels.SegmentKernel(seg))
    for t in (np.nan, np.inf):
        with pytest.raises(ValueError, match="NaN or infinity"):
            interp.evaluate(t)
    with pytest.raises(TypeError, match="Segment"):
        kernels.SegmentKernel(object())
    with pytest.raises(ValueError, match="spline kernel"):  # coefficients of 2 pieces, 3 breakpoints, 4 rotations
        kernels.SplineKernel(0.0, 1.0, np.zeros((4, 2, 3)), np.arange(3.0), np.zeros((4, 2, 3)), np.arange(4.0),
                             np.zeros((3, 3, 3)), 1e-2, 3.0)
    with pytest.raises(ValueError, match="spline kernel"):  # one breakpoint: no piece to evaluate
        kernels.SplineKernel(0.0, 1.0, np.zeros((4, 0, 3)), np.zeros(1), np.zeros((4, 0, 3)), np.zeros(1),
                             np.zeros((1, 3, 3)), 1e-2, 3.0)
