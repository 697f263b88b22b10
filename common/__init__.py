"""The bottom layer: drive and video readers and shared constants; imports no other package of the project."""
