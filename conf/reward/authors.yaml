# The paper's weights with the authors' code's distance term (midpoint distance in cells)
collision: -1000.0
stop: -10.0
distance: -1.0
time: -1.0
goal: 10000.0
metric: center
scale: 1.0
