"""The rerun dashboard: a live sink for the companion, tlog replay and the paper recordings.

``RerunSink`` (sink.py) is what a control loop uses; ``dashboard.Layout`` names the entities
(ENTITIES.md lists them); ``blueprint`` lays them out; ``rerun_api`` is the only module that
calls rerun itself.
"""

from .sink import FleetSink, RerunSink, VehicleSink, add_viewer_args

__all__ = ["FleetSink", "RerunSink", "VehicleSink", "add_viewer_args"]
