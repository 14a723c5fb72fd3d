"""Developer tools run by `./mocap` (not part of the built extension)."""
