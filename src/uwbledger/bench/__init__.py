"""uwbledger.bench -- benchmarks and certificates, apart from the library (``uwbledger bench ...``).

* :mod:`~uwbledger.bench.roles`: allocation latency and quality, baselines in the same run;
* :mod:`~uwbledger.bench.roles_bounds`: lower bounds and exact enumeration that certify it;
* :mod:`~uwbledger.bench.localization`: solver latency and accuracy;
* :mod:`~uwbledger.bench.pipeline`: ``uwbledger run`` speed, in-process vs on the embedded ledger;
* :mod:`~uwbledger.bench.ledger`: submit->commit latency of the ledger backends;
* :mod:`~uwbledger.bench.ledger_session`: its paced tick loop, ``bench_session``, on any backend's session;
* :mod:`~uwbledger.bench.fabric`: the Fabric rows of it, on a fresh network;
* :mod:`~uwbledger.bench.fabric_load`: a record + allocate load with an acknowledgement log, for fault tests.

Nothing in the library imports this package.
"""
