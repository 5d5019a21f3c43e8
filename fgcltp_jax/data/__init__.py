"""Touches, labels, language, dataset files and loaders."""
