"""Motion-capture frames reduced to their rigid bodies (sans-I/O): a NatNet frame of
:mod:`hardware.rospo.natnet` in, the poses and times the rig needs out (docs/natnet.md)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from hardware.pose_velocity import BodyPose
from hardware.rospo import natnet
from hardware.rospo.natnet import (
    FrameOfData,
)


@dataclass(frozen=True)
class RigidBodyFrame:
    """One motion-capture frame, reduced to its rigid bodies.

    ``time_s`` is the frame's own time (s): camera mid-exposure ticks / clock frequency when
    the server has them (NatNet >= 3), else the frame timestamp (>= 2.6), else frame number /
    nominal rate. Differentiate on it, never on ``received_at`` (the client loop's clock,
    kept for monitoring). ``bodies`` maps rigid-body id to pose; ``tracked`` is False when
    Motive flagged the pose stale or it is not finite. ``missed_frames`` counts frame numbers
    skipped right before this frame; ``restarted`` marks a new frame-number sequence.
    ``latency_s`` is Motive's transmit - mid-exposure time.
    """

    frame_number: int
    time_s: float
    bodies: Mapping[int, BodyPose]
    models_changed: bool = False
    recording: bool = False
    missed_frames: int = 0
    restarted: bool = False
    timestamp_s: float | None = None
    latency_s: float | None = None
    received_at: float = 0.0



def frame_time_s(
    frame: FrameOfData,
    clock_frequency_hz: int | None,
    time_base: str = "mid_exposure",
    nominal_rate_hz: float = 120.0,
) -> float:
    """A frame's time (s) on the server's time base: mid-exposure ticks / clock frequency
    (NatNet >= 3) when ``time_base`` is ``"mid_exposure"`` and both are known, else the frame
    timestamp (>= 2.6), else ``frame_number / nominal_rate_hz`` (2.5 carries no time)."""
    ticks = frame.stamp_camera_mid_exposure
    if time_base == "mid_exposure" and ticks is not None and clock_frequency_hz:
        return ticks / clock_frequency_hz
    if frame.timestamp is not None:
        return frame.timestamp
    return frame.frame_number / nominal_rate_hz


def rigid_body_frame(
    frame: FrameOfData,
    clock_frequency_hz: int | None,
    time_base: str = "mid_exposure",
    nominal_rate_hz: float = 120.0,
    missed_frames: int = 0,
    restarted: bool = False,
    received_at: float = 0.0,
) -> RigidBodyFrame:
    """Reduce a decoded frame to its rigid bodies and time (pure)."""
    bodies = {
        rb.id: BodyPose(
            rb.position,
            rb.orientation,
            rb.tracking_valid and natnet.is_finite_pose(rb),
        )
        for rb in frame.rigid_bodies
    }
    latency = None
    if (
        clock_frequency_hz
        and frame.stamp_transmit is not None
        and frame.stamp_camera_mid_exposure is not None
    ):
        latency = (frame.stamp_transmit - frame.stamp_camera_mid_exposure) / clock_frequency_hz
    return RigidBodyFrame(
        frame_number=frame.frame_number,
        time_s=frame_time_s(frame, clock_frequency_hz, time_base, nominal_rate_hz),
        bodies=bodies,
        models_changed=frame.tracked_models_changed,
        recording=frame.is_recording,
        missed_frames=missed_frames,
        restarted=restarted,
        timestamp_s=frame.timestamp,
        latency_s=latency,
        received_at=received_at,
    )
