"""What every part of the package uses: atomic file writes, torch thread settings, features extractors."""
