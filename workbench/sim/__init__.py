"""The simulator: any rig's machine, grate and cameras with rocks settled on the grate, rendered as RGB-D with exact
ground truth. Its sites (assets/rigs/): the paper's scaled lab and a pedestal breaker over a raised grate."""
