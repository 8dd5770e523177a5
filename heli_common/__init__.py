"""Dependency-free foundation shared by every layer: errors, validation, file output, progress."""
