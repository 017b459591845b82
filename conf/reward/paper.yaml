# The paper's reward weights (section 5.1); scale multiplies the total (a positive scale does not change
# what is optimised)
collision: -1000.0
stop: -10.0
distance: -1.0
time: -1.0
goal: 10000.0
metric: frobenius   # or center (the authors' code)
scale: 1.0
