"""Simulated rover world: scenarios (TOML), a numpy ray-casting RGB-D renderer and the rover that
drives a scenario and yields frames with poses and ground truth. numpy only (no torch): the
bridge runs it on the rover side."""

from crossmaps.shared.sim.render import RenderedView, Renderer
from crossmaps.shared.sim.scenario import (
    PlacedObject,
    QuerySpec,
    RemoveEvent,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    scenario_from_toml,
    shipped_scenarios,
)
from crossmaps.shared.sim.world import SimFrame, SimWorld, odom_offset

__all__ = [
    "PlacedObject",
    "QuerySpec",
    "RemoveEvent",
    "RenderedView",
    "Renderer",
    "Scenario",
    "ScenarioError",
    "SimFrame",
    "SimWorld",
    "load_scenario",
    "odom_offset",
    "parse_scenario",
    "scenario_from_toml",
    "shipped_scenarios",
]
