"""How the library's progress bars behave (tqdm; a widget in a notebook, a line on a terminal)."""

#: Seconds before a progress bar shows. A job done sooner shows none. In a notebook the bar's widget is
#: then built well before it is displayed: JupyterLab's widget manager gives up on a view whose model
#: it has not built within 2 s ('Error displaying widget: model not found'), which a bar displayed at
#: once can hit on a busy 2-core machine.
BAR_DELAY = 1.0
