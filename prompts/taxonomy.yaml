# The label vocabulary of route-segment labeling (clap/labeling). Its hash enters every labeling and partition
# cache key: editing a value re-labels every route and rebuilds every partition that used it.
# The first values of each list are the paper's (appendix A); the rest name the decisions and scene components the
# synthetic world's scenarios need (following a slow lead vehicle, a vulnerable road user crossing, road geometry).
version: 1
longitudinal:
  stop_static: "come to a full stop for a static reason (stop line, sign, red light) and wait"
  yield_agent: "slow or stop to give way to another road user"
  speed_adapt: "change speed for the scene ahead (a work zone, an obstacle, a bend)"
  keep_speed: "hold the current speed; no longitudinal decision"
  follow_lead: "match the speed of a slower vehicle ahead in the lane"
lateral:
  lane_keep: "stay centred in the current lane"
  nudge_out: "move partly or fully out of the lane to pass something, then return"
  turn: "follow a turn or a bend sharp enough to need steering effort"
component:
  yield_stop_high: "a stop sign, stop line or signal that obliges a stop"
  critical_obj_high: "a stationary object in the driving path (a stalled car, debris)"
  odd_construction: "a work zone: cones, barriers, warning signs"
  vru_crossing_high: "a pedestrian or cyclist on or about to enter the road"
  road_geometry_high: "the road itself: a sharp bend, a narrowing"
  slow_lead_vehicle: "a slow vehicle ahead in the lane (a bus pulling out, a truck)"
  none: "nothing in the scene drives the decision"
uncertainty:
  low: "the decision follows from what the frames show"
  medium: "the decision depends on what another road user will do"
  high: "the frames leave the decision open"
