"""ctrlbox.analysis: the study. Experiment files and the result files' formats here; the grid that
trains and evaluates cells in ``grid/``; the reproduction report built from the result files in
``report/``. Installed as ``ctrlbox.analysis``; the core never imports it."""
