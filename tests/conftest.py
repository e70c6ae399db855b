import os

# highway-env renders frames through pygame; "dummy" would make them all zeros.
os.environ.pop("SDL_VIDEODRIVER", None)
