# The paper's 4-car parking-lot conflict (shared/reference/parking_4v.md)
name: parking_4v
cell_size: 2.5
map:                 # first row = highest y (y = 13); '#' wall, '.' free
  - "##############"
  - "##############"
  - "##############"
  - "######.##.####"
  - "######.##.####"
  - "######.##.####"
  - "#............#"
  - "#............#"
  - "######.#.#####"
  - "######.#.#####"
  - "######.#.#####"
  - "##############"
  - "##############"
  - "##############"
vehicles:
  - id: 0
    start: {front: [6, 8], back: [6, 7]}
    goal:  {front: [12, 6], back: [11, 6]}
    on_arrival: leave
  - id: 1
    start: {front: [8, 7], back: [9, 7]}
    goal:  {front: [6, 3], back: [6, 4]}
    on_arrival: stay
  - id: 2
    start: {front: [6, 5], back: [6, 4]}
    goal:  {front: [1, 7], back: [2, 7]}
    on_arrival: leave
  - id: 3
    start: {front: [5, 6], back: [4, 6]}
    goal:  {front: [6, 10], back: [6, 9]}
    on_arrival: stay
# the parked cars beside the open slots (cell centre +- half the car width); the outer walls
# are not obstacles: the rear-axle point is bounded by `bounds` instead
obstacles:
  - [[2.85, 7.5], [14.65, 7.5], [14.65, 13.75], [2.85, 13.75]]
  - [[17.85, 7.5], [19.65, 7.5], [19.65, 13.75], [17.85, 13.75]]
  - [[22.85, 7.5], [32.15, 7.5], [32.15, 13.75], [22.85, 13.75]]
  - [[2.85, 21.25], [14.65, 21.25], [14.65, 27.5], [2.85, 27.5]]
  - [[17.85, 21.25], [22.15, 21.25], [22.15, 27.5], [17.85, 27.5]]
  - [[25.35, 21.25], [32.15, 21.25], [32.15, 27.5], [25.35, 27.5]]
bounds: {x: [2.5, 32.5], y: [7.5, 27.5]}
vehicle: {length: 3.9, width: 1.8, wheelbase: 2.5, rear_overhang: 0.6,
          v: [-2.5, 2.5], delta: [-0.85, 0.85], a: [-1.5, 1.5], omega: [-1.0, 1.0]}
