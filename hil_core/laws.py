"""Control laws (`control.law`): the registry every part of the project reads to know the laws.

A law registers once, where it is written (the built-ins at the end of controller/law.py; a package
through an entry point in the group "grind.laws", see examples/custom_law/):

    LAWS.register("my_law", section=MyLawConfig, factory=make_my_law, description="...",
                  plot_label="...", analysis=analyse_my_law)

  section      its pydantic section, at control.<name> (validated with every config, whichever law runs;
               None: the law has no keys of its own)
  factory      factory(cfg) -> a ControlLaw (controller/law.py states the interface)
  description  one line for `grind laws` and the docs
  hooks (all optional):
    plot_label        the label of the plots' second panel (ControlOutput.kn; default "force side in charge
                      (0..1)")
    plot_title        plot_title(cfg) -> words added to the plots' title (the paper's: ", kn = 10")
    analysis          analysis(cfg, grind.analyze.LoopContext) -> {"limit_loop": {...}, "force_loops": [...]}
                      for `grind analyze` (without one, it says the law registers none); a function or its
                      "module:function" name (the built-ins' live in grind/analyze.py, a layer up)
    analysis_report   analysis_report(limit_loop) -> the report's lines for it

A law built on controller.law.PathLaw also gets the tare and the nominal-force registration
(control.tare, control.nominal_force_N); one built on ShiftedReferenceLaw the position loop's integral
action and friction compensation too. The paper's law (HybridForceLaw) keeps eq. 9 as written.

An installed package's law is then chosen like a built-in one: `control.law: my_law` in grind sim / up /
sweep and the services, its section validated with the config (exit 2 naming the key).
"""

from __future__ import annotations

from protocol.registry import Registry

LAWS = Registry("control law", entry_points="grind.laws", modules=("controller.law",))

LawName = LAWS.name_type()  # a registered law's name
