# The paper's weights with the authors' code's distance term (midpoint distance in cells)
metric: center
