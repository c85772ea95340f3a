# Named scenarios from the paper (paper_grf_transport.tex, "Experiments").
# Data, not code: hil/scenarios.py reads this file.  A scenario may name a
# `base` whose fields it inherits (nested mappings are merged).
#
# Units: metres, seconds, kilograms, radians.  The arena is centred on (0, 0).
# object.pose is [x, y, yaw]; object.size is [w, h] for rectangles and the
# circumradius for octagons / triangles.  controller: GRFParams overrides;
# `profile: paper-sim | paper-real` first brings that profile's constants.
# robots.placement: robots placed uniformly at random (seeded) inside
# robots.region ([xmin, ymin, xmax, ymax], default the whole arena), clear of
# walls, obstacles, the object and each other.

_sim_base:
  description: "paper simulation setting (4 x 4 m arena, lambda 0.5)"
  arena: {width_m: 4.0, height_m: 4.0, obstacles: []}
  object: {shape: rectangle, size: [0.4, 0.5], mass_kg: 0.2, friction: 0.5, pose: [-0.85, 0.0, 0.0]}
  goal: [0.85, 0.0]
  robots: {count: 10, spec: epuck1}
  # The simulation code's constants: lambda 0.5, dt 0.5, vmax 0.06, mass 8000.
  controller: {profile: paper-sim}
  mapping: sim
  max_time_s: 1200.0

real-robot:
  description: "paper's e-puck run: 2 x 2 m, 5 e-pucks at random, object 0.14 x 0.48 m, 550 g, lambda 0.3, goal 1.1 m ahead"
  arena: {width_m: 2.0, height_m: 2.0, obstacles: []}
  object: {shape: rectangle, size: [0.14, 0.48], mass_kg: 0.55, friction: 0.5, pose: [-0.45, 0.0, 0.0]}
  goal: [0.65, 0.0]
  robots: {count: 5, spec: epuck1}
  # The spec's simulation constants with lambda 0.3 (grf_controller_spec.md, "Plant notes").
  controller: {profile: paper-sim, sensing_radius_m: 0.3}
  mapping: sim
  max_time_s: 900.0
  paper_transport_time_s: 448
real-robot-paper-real:
  base: real-robot
  description: "the paper's e-puck run with the authors' real-robot node (src/real.cpp): profile paper-real"
  # lambda 0.30, safe zone 0.15, mass 7, vmax 0.30, dt 0.01, 100 proposals,
  # 15 Hz, the e-puck wheel mapping (hil/grf_controller.py PROFILE_CONSTANTS).
  controller: {profile: paper-real}

scalability-2:
  base: _sim_base
  description: "scalability: 2 robots, object 0.5 x 0.4 m, 200 g, goal 1.7 m"
  robots: {count: 2}
  paper_transport_time_s: 829
scalability-4:
  base: scalability-2
  description: "scalability: 4 robots"
  robots: {count: 4}
  paper_transport_time_s: 593
scalability-10:
  base: scalability-2
  description: "scalability: 10 robots"
  robots: {count: 10}
  paper_transport_time_s: 324
scalability-20:
  base: scalability-2
  description: "scalability: 20 robots"
  robots: {count: 20}
  paper_transport_time_s: 278

# Adaptability: the object must travel 2.6 m and turn a corner: it starts in
# one corner region and the goal lies in the diagonally opposite one.
adaptability-ideal:
  base: _sim_base
  description: "adaptability: 10 robots, goal 2.6 m away across the arena, ideal"
  object: {pose: [-0.92, -0.92, 0.7853981634]}
  goal: [0.92, 0.92]
  max_time_s: 1500.0
  paper_transport_time_s: 438
adaptability-failures:
  base: adaptability-ideal
  description: "adaptability: 4 of 10 robots fail for good while pushing (p = 0.0005 per tick)"
  failures: {max_failures: 4, probability_per_tick: 0.0005}
  paper_transport_time_s: 596
adaptability-goal-change:
  base: _sim_base
  description: "adaptability: the goal moves 1.3 m in another direction when 1.3 m remain (2.6 m in all)"
  object: {pose: [-1.3, -0.65, 0.0]}
  goal: [1.3, -0.65]
  goal_change: {trigger_distance_m: 1.3, new_goal: [0.0, 0.65]}
  max_time_s: 1500.0
  paper_transport_time_s: 449

# Robustness: three shapes, each at 1x / 2x size and 1x / 2x mass, goal 2.6 m away.
_robust_base:
  base: _sim_base
  object: {pose: [-1.3, 0.0, 0.0], mass_kg: 0.2}
  goal: [1.3, 0.0]
  max_time_s: 1500.0
robustness-rectangle:
  base: _robust_base
  description: "robustness: rectangle 0.4 x 0.5 m, 200 g"
  object: {shape: rectangle, size: [0.4, 0.5]}
robustness-rectangle-2size:
  base: robustness-rectangle
  description: "robustness: rectangle at double size (0.8 x 1.0 m)"
  object: {size: [0.8, 1.0]}
robustness-rectangle-2mass:
  base: robustness-rectangle
  description: "robustness: rectangle at double mass (400 g)"
  object: {mass_kg: 0.4}
robustness-rectangle-2size-2mass:
  base: robustness-rectangle-2size
  description: "robustness: rectangle at double size and mass"
  object: {mass_kg: 0.4}
robustness-octagon:
  base: _robust_base
  description: "robustness: octagon, circumradius 0.27 m (area ~ the rectangle's), 200 g"
  object: {shape: octagon, size: 0.27}
robustness-octagon-2size:
  base: robustness-octagon
  description: "robustness: octagon at double size"
  object: {size: 0.54}
robustness-octagon-2mass:
  base: robustness-octagon
  description: "robustness: octagon at double mass"
  object: {mass_kg: 0.4}
robustness-octagon-2size-2mass:
  base: robustness-octagon-2size
  description: "robustness: octagon at double size and mass"
  object: {mass_kg: 0.4}
robustness-triangle:
  base: _robust_base
  description: "robustness: equilateral triangle, circumradius 0.39 m (area ~ the rectangle's), 200 g"
  object: {shape: triangle, size: 0.39}
robustness-triangle-2size:
  base: robustness-triangle
  description: "robustness: triangle at double size"
  object: {size: 0.78}
robustness-triangle-2mass:
  base: robustness-triangle
  description: "robustness: triangle at double mass"
  object: {mass_kg: 0.4}
robustness-triangle-2size-2mass:
  base: robustness-triangle-2size
  description: "robustness: triangle at double size and mass"
  object: {mass_kg: 0.4}

waypoints:
  base: _sim_base
  description: "object transport through a sequence of goals in an arena with obstacles"
  arena:
    obstacles:
      - [[-0.3, -0.6], [0.3, -0.6], [0.3, 0.9], [-0.3, 0.9]]
      - [[1.2, 1.4], [2.0, 1.4], [2.0, 2.0], [1.2, 2.0]]
      - [[-2.0, 1.3], [-1.3, 1.3], [-1.3, 2.0], [-2.0, 2.0]]
  object: {pose: [-1.2, -1.0, 0.0]}
  goal: null
  waypoints: [[0.0, -1.3], [1.2, -0.9], [1.2, 0.7]]
  max_time_s: 2400.0
