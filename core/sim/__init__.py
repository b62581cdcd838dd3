"""The simulator (pybullet, DIRECT mode) — the embedded default behind the robot protocol.

* :mod:`core.sim.scenes` — frozen, JSON-backed :class:`SceneSpec` (``scenes/<name>.json``): the
  gesture kind (``task``), the rig's robots (two PSMs on the retraction rig), its objects (a flap,
  none, or a thread on tissue), the calibration error model, the checkerboard background;
  ``sample_flap_scene(rng)`` for training the flap U-Net, ``sample_retraction_scene(rng)`` for the
  retraction benchmark.
* :mod:`core.sim.textures` — procedural tissue and laparoscopic textures from a seed, paper 003's
  green checkerboard and its ground truth.
* :mod:`core.sim.bodies` — pure data: ``BodyVisual``, ``WorldState``, the hinged-flap geometry,
  the thread and tissue visuals, the PSM/ECM visuals, ``rest_state(spec)``.
* :mod:`core.sim.render` — ``StereoRenderer``: its own client; renders a spec or a snapshot
  into a ``StereoFrame`` (RGB pair, z-depth, segmentation; ``render_labelled`` adds the right
  image's labels and the body seen at each pixel).
* :mod:`core.sim.arms` — ``SimPSM``/``SimECM``: DH-built arms behind ``core.robots.base.Robot``,
  velocity-limited, clamped, with the hand-eye error model.
* :mod:`core.sim.world` — ``World``: physics stepping at 5 ms, the flap or the thread as a
  physical body, ``world.robots`` by name (``psm1``, ``psm2``, ``ecm``).
* Thread grasping (paper 002): :mod:`core.sim.thread_body` (tissue height field, the thread as a
  chain of links), :mod:`core.sim.grasp` (the jaws hold a link they enclose),
  :mod:`core.sim.thread_scenes` (seeded scene sampler, the six scene files),
  :mod:`core.sim.calibration` (hand-eye and stereo errors as Table IV's E3),
  :mod:`core.sim.thread_world_frames` (frames with ground truth for the thread U-Net),
  :mod:`core.sim.thread_images` (the image generator the U-Net was trained on).

* Suturing (paper 001): :mod:`core.sim.raven_arms` (``SimRaven``: a Raven II arm, the cable error
  between command and motion), :mod:`core.sim.suture_bodies` (phantom geometry, marker grasper,
  visuals), :mod:`core.sim.suture_world` (``SutureWorld``: two arms, the CTX needle's grasp rule,
  the spring-mounted phantom, ``rig.truth``); :func:`core.sim.world.build_rig` builds the rig of
  any scene.

Threading rule, in one line: one pybullet client per object, used by one thread; what crosses
threads is ``world.snapshot()`` (frozen data), rendered by a ``StereoRenderer`` of that thread.
"""
