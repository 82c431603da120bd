"""The dashboard's layout: a tab per station (stereo + gaze, 3-D arms, status, F/T, joints), a fleet tab."""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

from services.dashboard.log import (
    TIMELINE_WALL,
    arm_path,
    ft_path,
    joints_path,
    station_path,
    stereo_path,
    world_path,
)


def _window(seconds: float) -> rrb.VisibleTimeRange:
    """The last `seconds` before the time cursor on the wall-clock capture timeline."""
    return rrb.VisibleTimeRange(
        TIMELINE_WALL,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-seconds),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )


def station_tab(station: str, plot_window_s: float) -> rrb.Container:
    root = station_path(station)
    window = _window(plot_window_s)

    def plot(origin: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=window)

    eyes = [
        rrb.Spatial2DView(origin=stereo_path(station, eye), name=f"{eye} eye + gaze")
        for eye in ("left", "right")
    ]
    arms = rrb.Spatial3DView(
        origin=world_path(station),
        contents=[f"{arm_path(station, a)}/**" for a in ("left", "right")],
        name="arms (FK of encoders)",
        # From behind and above the operator, looking at the table between the arms (world frame, m).
        eye_controls=rrb.EyeControls3D(
            position=[-1.0, -0.9, 1.9], look_target=[0.45, 0.0, 0.8], eye_up=[0, 0, 1]
        ),
    )
    status = rrb.TextDocumentView(origin=f"{root}/status", name="status")
    ft = [
        plot(ft_path(station, arm, q), f"{arm} {'force' if q == 'force' else 'torque'}")
        for arm in ("left", "right")
        for q in ("force", "torque")
    ]
    joints = [
        plot(joints_path(station, "left"), "left joints"),
        plot(joints_path(station, "right"), "right joints"),
        plot(f"{root}/joints/gripper", "grippers"),
        plot(f"{root}/ingest", "ingest counters"),
    ]
    return rrb.Vertical(
        rrb.Horizontal(*eyes, arms, status, column_shares=[3, 3, 3, 2]),
        rrb.Horizontal(*ft),
        rrb.Horizontal(*joints),
        row_shares=[6, 3, 3],
        name=station,
    )


def fleet_tab(stations: Sequence[str]) -> rrb.Container:
    return rrb.Horizontal(
        rrb.Vertical(
            rrb.TextDocumentView(origin="ingest/summary", name="ingest"),
            rrb.TextDocumentView(origin="dashboard/status", name="dashboard"),
        ),
        rrb.TimeSeriesView(origin="ingest/rejected", name="ingest: rejected by reason"),
        rrb.TextLogView(
            origin="stations", contents=[f"{station_path(s)}/events" for s in stations], name="episode events"
        ),
        name="fleet",
    )


def build(stations: Sequence[str], plot_window_s: float = 10.0) -> rrb.Blueprint:
    """The whole layout for the stations seen so far (sorted), the fleet tab last."""
    tabs = [station_tab(s, plot_window_s) for s in sorted(stations)]
    return rrb.Blueprint(
        rrb.Tabs(*tabs, fleet_tab(sorted(stations)), active_tab=0),
        rrb.TimePanel(timeline=TIMELINE_WALL, state="collapsed"),
        collapse_panels=True,
    )
