"""What the notebooks show a student: exercises and their checks, widgets, the figures' plotting
functions and the notebook runner with its presets. The top stage: nothing in the library imports it
except ``cli``.
"""
