"""The bridge from a trained run to a deployable ROM folder (torch is imported lazily).

``folder.export_rom``   run folder -> verified ROM folder (``llnn export``, ``cli.py``)
``reference``           the contract functions computed independently in torch
``verify``              samples, comparisons, :class:`verify.VerificationError`
``codegen``             C sources, compilation, loading back with ``casadi.external``
"""
