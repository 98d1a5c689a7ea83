"""Helpers of `rcmact report`: table rendering (formats.py) and matplotlib figures (plots.py)."""
