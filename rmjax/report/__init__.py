"""The report of an experiment: ``report.md`` and ``plots/`` from its stored runs.

- :mod:`rmjax.report.results`: :func:`~rmjax.report.results.load` (public as
  ``rmjax.results.load``), every run's metrics as one pandas DataFrame;
- :mod:`rmjax.report.markdown`: :func:`~rmjax.report.markdown.write_report`, the tables and
  the page (reads the runs through :mod:`rmjax.store`);
- :mod:`rmjax.report.plots`: learning curves, the final comparison, a task's own plots;
- :mod:`rmjax.report.aggregates`: rliable statistics over seeds (IQM with bootstrap
  intervals, probability of improvement, performance profiles) and their figures;
- :mod:`rmjax.report.reference`: the original code's published results, drawn beside ours;
- :mod:`rmjax.report.style`: the figures' backend, colours and saving.

Each module imports only modules listed after it.
"""
