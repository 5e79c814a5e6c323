"""Thin typer command line for snare-feat: parses options and calls library functions."""
