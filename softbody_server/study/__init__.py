"""Studies of the physics: accuracy against cost, and the largest stable step.

- :mod:`~softbody_server.study.theory`: closed forms and directly solved references.
- :mod:`~softbody_server.study.cases`: the study's scenes (spring, cantilever, bunny).
- :mod:`~softbody_server.study.runner`: one timed run with its samples and energy record.
- :mod:`~softbody_server.study.reference`: the compiled RK4 loop used for fine-step references.
- :mod:`~softbody_server.study.accuracy`: the sweep and its CSV / PNG / Markdown outputs.
- :mod:`~softbody_server.study.stability`: bisection of the largest stable explicit step.
"""
