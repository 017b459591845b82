# The paper's weights with the path distance term: the fewest moves of the car alone to its goal under the
# env's rules (the planner's BFS), instead of the straight-line Frobenius distance that pulls a car in a
# dead end, or facing away from its exit, towards its goal through the walls
metric: path
