"""Layouts of the CliffWalking family (S start, G goal, . walkable, C cliff)."""
