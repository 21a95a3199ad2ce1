"""Figures (matplotlib, headless) and reports. Nothing in the library imports this package."""
