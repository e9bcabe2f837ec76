"""Tracking: answering a moving target frame after frame, natural, smooth and exact at once.

A stateless answer (:meth:`~iik_core.solver.Solver.solve` with ``refine``) is natural and exact
but each frame is chosen alone, so consecutive answers can come from neurons far apart in
posture space and the limb pops. Refining from the previous answer is smooth and exact but
drifts: nothing pulls it back to the postures people take. A tracked frame does both:

1. **Re-seed on a jump.** When the target lies farther than ``TELEPORT`` limb lengths from the
   previous answer's end effector (a teleport, a tracker coming back), the frame gets the
   stateless answer: crawling toward it from a posture that no longer applies would be worse.
2. **The natural goal.** The expected posture for the target (:mod:`.expected`: a
   density-weighted local-linear regression over the neurons whose end effectors lie near it,
   with the orientation and hint in its weights when given), the same estimate a stateless
   answer starts from. It estimates the posture a target comes from better than any one neuron
   does (on the CMU leg's held-out clip, each frame alone and refined, it puts the inner joints
   4.8 % of the limb from the capture's, the nearest neuron refined 6.2 %), and since a neuron
   enters and leaves its neighbourhood with a weight of zero, the goal moves continuously with
   the target instead of jumping between neurons. The previous answer plays no part in the
   goal: a goal held near it would hold on to a family of postures after the family stops
   fitting the motion; continuity is step 3's job.
3. **A rate-limited step toward it.** From the previous answer, every joint turns a share
   ``PULL`` of the way to the goal (along the shortest rotation), but by no more than its rate
   cap: the training motion's 99th-percentile rotation angle per frame
   (:class:`~iik_core.model.MotionRates`), scaled by how far the target moved against the
   training motion's median end-effector travel per frame (never below one frame's worth). The
   cap is thus the angular speed the motion itself asks for, and it does not depend on the
   caller's frame rate.
4. **Exact again.** Damped least squares from that stepped posture onto the target, inside the
   joint regions. It moves every joint at once by the smallest rotation that reaches the
   target, so a correction is spread over the chain rather than taken at the last joint, and
   near a straight knee (a singular posture) the damping keeps a small move of the target a
   small move of the limb.
5. **Walled off.** When a region keeps the stepped posture from the target (a straight knee
   stuck on its bound that must fold, say), the frame is solved from starts ever farther along
   the way to the natural goal (``WAY_OUT``) and takes the first that reaches, else the goal
   itself, else (plain targets) the goal refined by limited CCD, as a stateless answer is: the
   smallest change that reaches. Where none reaches, the target lies beyond what the regions let the limb
   reach. Then the search from the previous answer itself, without the step toward the goal,
   is kept when it ends within ``UNREACHED_SLACK`` limb lengths as near the target: out of
   reach, that step only drags the limb into another family of the postures nearest the
   target (the CMU hand stretched past its reach on 131_03: its largest change, noisy, 118° →
   65°). And since each refinement's last steps then only slide the limb along those postures,
   every refinement of a tracked frame ends after three steps in a row that each gain less
   than ``STALL`` of its cost: that halves the cost of such frames (CMU arm, 131_03's 43 frames
   out of reach: 166 → 68 µs median) and leaves their error as it was.
6. **Re-routes spread over frames.** When a joint sits on a bound of its region, reaching the next
   target can ask the other joints to re-route at once, and the knee or elbow then swings by
   several times the target's own travel. A frame whose inner joints would travel more than
   ``REROUTE`` × ``INNER_TRAVEL`` × the target's travel (or the training motion's 99th
   percentile per frame, whichever is larger) takes only ``INNER_TRAVEL`` × of it, closes what
   it can of the gap with the last joint (which moves no inner joint), and leaves the rest to
   the next frames: the end effector lags there for a frame or two rather than the limb popping.

The answer therefore reaches the target as refine does (step 4), changes no faster than the
motion asks (steps 3 and 4 start from the previous answer and change it minimally), and is
pulled back to the posture map's manifold a little every frame (step 3's goal is a natural
posture). With an orientation, steps 2 and 4 meet it too (position first); with a hint, step 2
prefers goals with the knee or elbow toward it and step 4 keeps it there.

A track holds no state here: the caller (or the service's WebSocket track) passes the previous
answer's channel values with each frame, in any encoding; the answer's channels are the
encoding nearest them (:func:`~.posture.to_channels`), so a track never jumps by a turn or
switches branch. The whole frame is one compiled call (:func:`_track`) on the solver's two
buffers (:attr:`~.solver.Solver.flat`): at tens of frames per second per limb and per client, the
Python glue between the steps, or the dispatch of thirty arrays, would cost more than the steps.
What a frame asks (tolerance, orientation, hint) travels in one array whose entries the
``ASK_*`` constants name.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numba
import numpy as np

from . import flat as fx
from .expected import estimate, estimate_for_goal
from .kinematics import _frame_quaternion, distance, forward, joint_quaternions_into, set1, set2
from .limits import ARC, SWING_TWIST, boundary_normals, hinge_pressed, on_boundary, project
from .posture import from_channels, step_toward, to_channels, toward
from .refine import HALVINGS, HINT_SCALE, ORIENTATION_SCALE, _ORIENTATION_TOLERANCE, _dls_scratch, _refine, \
    refine_dls_in

if TYPE_CHECKING:  # the solver imports this module
    from .goal import Goal
    from .solver import Solver

TELEPORT = 0.4  # limb lengths between the previous end effector and the target
PULL = 0.25  # share of the way to the natural goal taken per frame, before the rate cap
INNER_TRAVEL = 1.2  # an inner joint may travel this many times the target's travel in one frame
REROUTE = 2.0  # ... and a frame counts as a re-route only when it asks for this many times more
UNPIN = 0.2  # share of the way to its region's middle a joint stuck on a bound is moved when walled off
RATE_FLOOR = 1.0  # the rate caps never fall below this many training frames' worth
UNREACHED_SLACK = 0.001  # limb lengths: out of reach, the search from the previous answer wins within this
STALL = 1e-6  # a refinement ends after three steps in a row that each gain less than this share of its cost
WAY_OUT = (0.125, 0.25, 0.5)  # shares of the way to the natural goal tried when a region walls a frame off
BOUND_SLACK_DEG = 1e-6  # a joint this close to a bound of its region rests on it


class TrackStep(NamedTuple):
    """One tracked frame's answer (a named tuple: one is built per frame)."""

    dofs: np.ndarray  # channel values, the encoding nearest the previous answer's
    coords: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray  # (n_joints, 4) each joint's local rotation
    orientation: np.ndarray  # (4,) the end-effector frame as a quaternion
    error: float  # end-effector distance to the target
    neuron: int
    iterations: int


# What a frame asks, packed in one array (``asked``): a compiled call's cost grows with its
# argument count. Named by these offsets.
ASK_ORIENTATION_WEIGHT = 0  # the orientation's weight, 0 for none
ASK_ORIENTATION_PULL = 1  # its weight in the damped steps' residual
ASK_HINT_WEIGHT = 2
ASK_HINT_PULL = 3
ASK_TOLERANCE = 4
ASK_MAX_ITERATIONS = 5
ASK_ORIENTATION = 6  # 4 numbers: the wanted end-effector orientation, w x y z
ASK_FRAME = 10  # 9 numbers: the same as a 3×3 matrix, row by row
ASK_HINT = 19  # 3 numbers
ASK_SIZE = 22

# The fixed constants of the steps above, one array read as a constant by the compiled frame.
(FIX_TELEPORT, FIX_PULL, FIX_INNER_TRAVEL, FIX_REROUTE, FIX_UNPIN, FIX_ORIENT_TOLERANCE, FIX_RATE_FLOOR, FIX_STALL,
 FIX_UNREACHED_SLACK) = range(9)
_FIXED = np.array([TELEPORT, PULL, INNER_TRAVEL, REROUTE, UNPIN, _ORIENTATION_TOLERANCE, RATE_FLOOR, STALL,
                   UNREACHED_SLACK])
_WAY_OUT = np.array(WAY_OUT)


def track_step(solver: "Solver", target: np.ndarray, previous: np.ndarray, goal: "Goal",
               tolerance: float, max_iterations: int) -> TrackStep | None:
    """One tracked frame (see the module notes) from the previous answer's channel values
    ``previous``; None when the target jumped (re-seed). ValueError when ``previous`` holds a
    NaN or an infinity."""
    limb = solver.limb
    oriented = goal.quaternion is not None and goal.orientation_weight > 0.0
    hinted = goal.hint is not None and goal.hint_weight > 0.0 and limb.n_joints >= 2
    if oriented or hinted:
        asked = np.zeros(ASK_SIZE)
        asked[ASK_TOLERANCE], asked[ASK_MAX_ITERATIONS] = tolerance, max_iterations
        asked[ASK_FRAME:ASK_FRAME + 9] = _EYE_LIST
        if oriented:
            asked[ASK_ORIENTATION_WEIGHT] = goal.orientation_weight
            asked[ASK_ORIENTATION_PULL] = (ORIENTATION_SCALE * goal.orientation_weight) ** 2
            asked[ASK_ORIENTATION:ASK_ORIENTATION + 4] = goal.quaternion
            asked[ASK_FRAME:ASK_FRAME + 9] = goal.frame.ravel()
        if hinted:
            asked[ASK_HINT_WEIGHT] = goal.hint_weight
            asked[ASK_HINT_PULL] = (HINT_SCALE * goal.hint_weight) ** 2
            asked[ASK_HINT:ASK_HINT + 3] = goal.hint
    else:  # the frame-rate case: only the limits change
        asked = _PLAIN_ASKED.copy()
        asked[ASK_TOLERANCE], asked[ASK_MAX_ITERATIONS] = tolerance, max_iterations
    n = limb.n_joints
    dofs, coords, positions = np.empty(limb.dof), np.empty(solver.space.size), np.empty((n + 1, 3))
    quaternions, orientation = np.empty((n, 4)), np.empty(4)
    neuron, iterations, status, error = _track(solver.flat.floats, solver.flat.ints, asked, target, previous, dofs,
                                               coords, positions, quaternions, orientation)
    if status == 1:
        return None
    if status == 2:
        raise ValueError("previous must hold finite numbers")
    return TrackStep(dofs, coords, positions, quaternions, orientation, float(error), int(neuron), int(iterations))


_EYE_LIST = np.eye(3).ravel().tolist()
_PLAIN_ASKED = np.zeros(ASK_SIZE)
_PLAIN_ASKED[ASK_FRAME:ASK_FRAME + 9] = _EYE_LIST


@numba.njit(cache=True, nogil=True)
def _track(fl, it, asked, target, previous, out_dofs, out_coords, out_positions, out_quaternions, out_orientation):
    """One tracked frame, assembled: ``(neuron, iterations, status, error)``, status 0 with the
    answer in the ``out_`` arrays, 1 for a jump (re-seed), 2 for a non-finite ``previous``.
    The channels, joint quaternions and end-effector orientation are computed here too: one
    compiled call per frame rather than several."""
    for c in range(previous.shape[0]):
        if not np.isfinite(previous[c]):
            return -1, 0, 2, np.nan
    kin = fx.kinematics(fl, it)
    frame = np.empty((3, 3))
    neuron, iterations, status = _track_frame(fl, it, kin, asked, target, previous, out_coords, out_positions, frame)
    if status != 0:
        return neuron, iterations, status, np.nan
    joint_quaternions_into(kin, out_coords, out_quaternions)
    set1(out_orientation, _frame_quaternion(frame))
    to_channels(out_coords, previous, kin[2], kin[3], kin[4], kin[5], out_dofs)
    return neuron, iterations, 0, distance(out_positions[out_positions.shape[0] - 1], target)


@numba.njit(cache=True, nogil=True)
def _natural_goal(fl, it, kin, asked, target, out):
    """Step 2: the expected posture for the target (and its orientation and hint) into ``out``,
    inside the regions; returns the neuron of largest weight."""
    w_o, w_h = asked[ASK_ORIENTATION_WEIGHT], asked[ASK_HINT_WEIGHT]
    if w_o > 0.0 or w_h > 0.0:
        return estimate_for_goal(fl, it, kin, target, asked[ASK_ORIENTATION:ASK_ORIENTATION + 4], w_o,
                                 asked[ASK_HINT:ASK_HINT + 3], w_h, out)
    return estimate(fl, it, kin, target, out)  # the tree finds the neighbours without a scan


@numba.njit(cache=True, nogil=True)
def _track_frame(fl, it, kin, asked, target, previous, out_q, out_positions, out_frame):
    """Steps 1 to 6 of the module notes; returns ``(neuron, iterations, status)``, status 1 for
    a jump (re-seed), else 0, the answer in the ``out_`` arrays."""
    kinds, cstart, chstart, axes, lkinds, lstart, ldata = kin[2], kin[3], kin[4], kin[5], kin[7], kin[8], kin[9]
    fixed, way_out = _FIXED, _WAY_OUT
    joint_step, centers = fx.f1(fl, it, fx.F_JOINT_STEP), fx.f1(fl, it, fx.F_CENTERS)
    ee_step, inner_step = fx.scalar(fl, it, fx.S_END_EFFECTOR_STEP), fx.scalar(fl, it, fx.S_INNER_STEP)
    length = fx.scalar(fl, it, fx.S_LIMB_LENGTH)
    teleport, pull, inner_travel = fixed[FIX_TELEPORT], fixed[FIX_PULL], fixed[FIX_INNER_TRAVEL]
    reroute, unpin, orient_tolerance = fixed[FIX_REROUTE], fixed[FIX_UNPIN], fixed[FIX_ORIENT_TOLERANCE]
    rate_floor, stall, unreached_slack = fixed[FIX_RATE_FLOOR], fixed[FIX_STALL], fixed[FIX_UNREACHED_SLACK]
    w_o, dls_weight = asked[ASK_ORIENTATION_WEIGHT], asked[ASK_ORIENTATION_PULL]
    w_h, hint_pull = asked[ASK_HINT_WEIGHT], asked[ASK_HINT_PULL]
    tolerance, max_iterations = asked[ASK_TOLERANCE], int(asked[ASK_MAX_ITERATIONS])
    goal_frame, hint = np.empty((3, 3)), np.empty(3)
    for i in range(9):
        goal_frame[i // 3, i % 3] = asked[ASK_FRAME + i]
    for i in range(3):
        hint[i] = asked[ASK_HINT + i]
    n = kin[0].shape[0]
    size = cstart[-1]
    last = np.empty(size)
    from_channels(previous, kinds, cstart, chstart, axes, last)
    project(last, kinds, cstart, chstart, axes, lkinds, lstart, ldata)
    before = np.empty((n + 1, 3))
    parents = np.empty((n, 3, 3))
    scratch_frame = np.empty((3, 3))
    forward(kin, last, before, parents, scratch_frame)
    travel = np.sqrt(np.sum((target - before[n]) ** 2))
    if travel > teleport * length:  # step 1
        return -1, 0, 1
    free = np.ones(n, dtype=np.int64)
    # what every refinement of the frame passes
    goals = (kin, target, goal_frame, dls_weight, hint, hint_pull, tolerance, orient_tolerance, max_iterations,
             length, _dls_scratch(kin, stall))

    # step 2: the natural goal
    natural = np.empty(size)
    neuron = _natural_goal(fl, it, kin, asked, target, natural)
    used = 0
    # step 3: a rate-limited step toward it
    scale = max(rate_floor, travel / ee_step)
    stepped = np.empty(size)
    step_toward(last, natural, pull, joint_step, scale, kinds, cstart, stepped)
    project(stepped, kinds, cstart, chstart, axes, lkinds, lstart, ldata)
    # step 4: exact again
    error, more = _onto(goals, stepped, free, out_q, out_positions, out_frame)
    used += more
    if error > tolerance:  # step 5: walled off
        start = np.empty(size)
        trial = np.empty(size)
        trial_positions = np.empty((n + 1, 3))
        trial_frame = np.empty((3, 3))
        for k in range(way_out.shape[0] + 1):
            if k == 0:  # the stuck posture, its joints on a bound moved toward their regions' middles
                _unpin(out_q, centers, unpin, kin, start)
            else:  # postures on the way to the natural goal
                toward(last, natural, way_out[k - 1], kinds, cstart, start)
                project(start, kinds, cstart, chstart, axes, lkinds, lstart, ldata)
            tried, more = _onto(goals, start, free, trial, trial_positions, trial_frame)
            used += more
            if tried <= tolerance:
                _copy_answer(trial, trial_positions, trial_frame, out_q, out_positions, out_frame)
                return neuron, used, 0
        # the natural goal itself, refined onto the target
        tried, more = _onto(goals, natural, free, trial, trial_positions, trial_frame)
        used += more
        if tried <= tolerance:
            _copy_answer(trial, trial_positions, trial_frame, out_q, out_positions, out_frame)
            return neuron, used, 0
        if tried < error:
            _copy_answer(trial, trial_positions, trial_frame, out_q, out_positions, out_frame)
            error = tried
        if w_o == 0.0 and w_h == 0.0:  # the natural goal refined as a stateless answer is (limited CCD)
            set1(trial, natural)
            scratch = goals[10]
            tried, more = _refine(kin, trial, target, tolerance, max_iterations, HALVINGS, True, length, scratch)
            set2(trial_positions, scratch[0])
            set2(trial_frame, scratch[4])
            used += more
            if tried <= tolerance:
                _copy_answer(trial, trial_positions, trial_frame, out_q, out_positions, out_frame)
                return neuron, used, 0
            if tried < error:  # out of reach: the nearest end found so far
                _copy_answer(trial, trial_positions, trial_frame, out_q, out_positions, out_frame)
                error = tried
        # Out of reach: the search from the previous answer itself, kept when it ends as near
        # the target as the nearest other (the pull toward the goal only drags the limb into
        # another family of the postures nearest the target).
        tried, more = _onto(goals, last, free, trial, trial_positions, trial_frame)
        used += more
        if tried <= error + unreached_slack * length:
            _copy_answer(trial, trial_positions, trial_frame, out_q, out_positions, out_frame)
            return neuron, used, 0
    # step 6: a re-route against a bound spread over frames
    if n >= 2 and on_boundary(out_q, kinds, cstart, lkinds, lstart, ldata, BOUND_SLACK_DEG):
        limit = max(inner_step, inner_travel * travel)
        if _inner_travel(out_positions, before) > reroute * limit:
            exact = out_q.copy()
            probe = np.empty(size)
            probe_positions = np.empty((n + 1, 3))
            low, high = 0.0, 1.0  # share of the way from last to exact: low keeps within the limit
            for _ in range(16):
                mid = 0.5 * (low + high)
                toward(last, exact, mid, kinds, cstart, probe)
                forward(kin, probe, probe_positions, parents, scratch_frame)
                if _inner_travel(probe_positions, before) <= limit:
                    low = mid
                else:
                    high = mid
            kept = np.empty(size)
            toward(last, exact, low, kinds, cstart, kept)
            # the last joint alone closes what it can of the gap: it moves no inner joint
            for j in range(n - 1):
                free[j] = 0
            error, more = _onto(goals, kept, free, out_q, out_positions, out_frame)
            used += more
    return neuron, used, 0


@numba.njit(cache=True, nogil=True)
def _unpin(q, centers, share, kin, out):
    """``out`` ← ``q`` with each joint that rests on a bound of its region turned a share
    ``share`` of the way to the region's middle."""
    kinds, cstart, chstart, axes, lkinds, lstart, ldata = kin[2], kin[3], kin[4], kin[5], kin[7], kin[8], kin[9]
    moved = np.empty(q.shape[0])
    toward(q, centers, share, kinds, cstart, moved)
    normals = np.empty((3, 3))
    set1(out, q)
    for j in range(kinds.shape[0]):
        pressed = False
        if lkinds[j] == SWING_TWIST:
            pressed = boundary_normals(q, j, kinds, cstart, lkinds, lstart, ldata, BOUND_SLACK_DEG, normals) > 0
        elif lkinds[j] == ARC:
            for c in range(cstart[j + 1] - cstart[j]):
                if hinge_pressed(q, j, c, kinds, cstart, lkinds, lstart, ldata, BOUND_SLACK_DEG) != 0:
                    pressed = True
        if pressed:
            for c in range(cstart[j], cstart[j + 1]):
                out[c] = moved[c]


@numba.njit(cache=True, nogil=True)
def _copy_answer(q, positions, frame, out_q, out_positions, out_frame):
    """A refinement's posture, positions and end frame as the frame's answer."""
    set1(out_q, q)
    set2(out_positions, positions)
    set2(out_frame, frame)


@numba.njit(cache=True, nogil=True)
def _onto(goals, start, free, q, positions, frame):
    """Damped least squares from ``start`` onto the frame's goals, into ``q``, ``positions`` and
    ``frame`` (``q`` may be ``start``); ``(error, iterations)``."""
    kin, target, goal_frame, dls_weight, hint, hint_pull, tolerance, orient_tolerance, max_iterations, length, \
        scratch = goals
    set1(q, start)
    error, iterations = refine_dls_in(kin, q, target, goal_frame, dls_weight, hint, hint_pull, tolerance,
                                      orient_tolerance, max_iterations, length, free, scratch)
    set2(positions, scratch[0])
    set2(frame, scratch[4])
    return error, iterations


@numba.njit(cache=True, nogil=True)
def _inner_travel(positions, before):
    """The largest distance an inner joint moved between two postures' positions."""
    most = 0.0
    for j in range(1, positions.shape[0] - 1):
        d = 0.0
        for i in range(3):
            d += (positions[j, i] - before[j, i]) ** 2
        most = max(most, d)
    return np.sqrt(most)
