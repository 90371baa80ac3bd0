"""vogs_cp.agents: the vehicle runtime, the launcher, the tools and the commands (docs/DESIGN.md, "Layout").
"""
