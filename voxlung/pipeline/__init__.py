"""From a scene to results: the one scene → mechanics factory and the runs built on it.

* :mod:`voxlung.pipeline.problems` — the lung model of a scene
  (:func:`~voxlung.pipeline.problems.build_model`), its material, constraints and one
  mechanics problem per load pattern (the one factory);
* :mod:`voxlung.pipeline.cycle` — the breathing cycle
  (:func:`~voxlung.pipeline.cycle.solve_cycle`);
* :mod:`voxlung.pipeline.chain` — the end-to-end chain: registration, calibrated model,
  fusion, inverse E*, validation (:func:`~voxlung.pipeline.chain.run_chain`);
* :mod:`voxlung.pipeline.compare` — one effect on and off.
"""
