"""uwbledger.bench -- benchmarks and certificates, apart from the library (``uwbledger bench ...``).

* :mod:`~uwbledger.bench.roles`: allocation latency and quality, baselines in the same run;
* :mod:`~uwbledger.bench.roles_bounds`: lower bounds and exact enumeration that certify it;
* :mod:`~uwbledger.bench.localization`: solver latency and accuracy;
* :mod:`~uwbledger.bench.pipeline`: ``uwbledger run`` speed, in-process vs on the embedded ledger.

Nothing in the library imports this package. (The ledger benchmarks are still
``uwbledger.ledger.bench`` and ``uwbledger.ledger.fabric.bench``.)
"""
