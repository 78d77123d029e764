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
    plot_label        the label of the plots' second panel (default "force side in charge (0..1)")
    analysis          analysis(cfg) -> dict of figures for `grind analyze` (default: none, and it says so)
    calibration       True if make_law may fit the tare and the nominal-force registration to it

An installed package's law is then chosen like a built-in one: `control.law: my_law` in grind sim / up /
sweep and the services, its section validated with the config (exit 2 naming the key).
"""

from __future__ import annotations

from protocol.registry import Registry

LAWS = Registry("control law", entry_points="grind.laws", modules=("controller.law",))

LawName = LAWS.name_type()  # a registered law's name
