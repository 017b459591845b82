# Small CNN for compact observations: a 2x2/stride-2 conv embeds each cell (at 2 px per cell), one 3x3
# conv, then an MLP head
name: small
channels: [8, 16]
kernels: [2, 3]
strides: [2, 1]
paddings: [0, 1]
hidden: [128]
dueling: false
legal_actions: false
decode_cells: false
