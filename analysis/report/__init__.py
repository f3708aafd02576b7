"""The reproduction report (``ctrlbox report``): what it reads (``inputs``), its tables
(``tables``), its statistics over seeds (``stats``), the answer and the paper's claims by stated
rules (``claims``, ``conclusion``), its figures (``figures``), and ``build``, which writes
``REPORT.md`` from them; ``command`` is the command line."""
