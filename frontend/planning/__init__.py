"""Onboard planning: the local obstacle map from keyframe depth (:mod:`.obstacle_map`), a 2.5D
grid planner (:mod:`.grid`: inflated occupancy, A*, any-angle shortcutting) and the autopilot that
flies the front end's estimates along the plan (:mod:`.autopilot`; the process: :mod:`.process`).

Everything is in the current node's frame N (gravity-aligned, shared/MODEL.md), re-anchored with
the front end's edges at every new node; nothing here knows the world frame W.
"""
