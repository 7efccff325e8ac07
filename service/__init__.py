"""The HTTP side of Heatskin and its command line."""
