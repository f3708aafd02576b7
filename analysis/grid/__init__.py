"""The experiment grid (``ctrlbox grid``): a cell's files, locks and run (``cells``), the engines
that run cells in parallel (``engines``: a process pool or Ray), the commands that make datasets,
run cells and show progress (``commands``, with the options they share in ``options``), and what is
done with finished cells (``finished``: probes, rig rows, shipping, verifying; ``probes``, ``rig``
and ``verify`` do the work)."""
