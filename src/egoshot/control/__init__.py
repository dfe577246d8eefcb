"""Closed-loop execution of trained policies: coarse/fine scheduling and safety limits."""
