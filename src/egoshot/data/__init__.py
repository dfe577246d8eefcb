"""Demonstrations: the demo format written by extract, and its export."""
