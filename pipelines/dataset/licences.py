"""The licences, citations and words of the recording sources, and the dataset's licence
combined from them (a dataset carries the licence of its sources).

synthetic → CC-BY-4.0, kitti → CC-BY-NC-SA-3.0, cityscapes → ``other`` (the Cityscapes
terms); ``bdd`` and ``video`` recordings are the user's, whose licence is declared with
``licences={"bdd": "cc-by-nc-4.0"}`` (a Hugging Face licence id, or a mapping
``{"license": "other", "license_name": ..., "license_link": ...}``); undeclared, the card
says ``unknown`` and :func:`pipelines.dataset.card_check.check_card` with
``for_publish=True`` refuses it. Recordings of several licences give ``license: other``
naming each.
"""

from __future__ import annotations

from pipelines.contracts.licence import Licence

SOURCE_LICENCES: dict[str, Licence | None] = {
    "synthetic": Licence("cc-by-4.0", text="rendered by d3nav's procedural world of unstructured traffic; the "
                                           "generated data are released under Creative Commons Attribution 4.0"),
    "kitti": Licence("cc-by-nc-sa-3.0", link="https://www.cvlibs.net/datasets/kitti/",
                     text="derived from the KITTI odometry benchmark, whose data are licensed Creative Commons "
                          "Attribution-NonCommercial-ShareAlike 3.0: non-commercial use only, derivatives share "
                          "alike, attribution to Geiger et al."),
    "cityscapes": Licence("other", name="cityscapes-terms", link="https://www.cityscapes-dataset.com/license/",
                          text="derived from Cityscapes-layout data (Cityscapes or IDD), whose terms allow "
                               "non-commercial research and teaching use only and forbid redistributing the "
                               "images; check that your use of the derived tokens and labels is covered"),
    # the user's own recordings: the licence must be declared (licences={"bdd": ...})
    "bdd": None,
    "video": None,
}

SOURCE_CITATIONS = {
    "kitti": ("Geiger, A., Lenz, P., Urtasun, R. \"Are we ready for Autonomous Driving? The KITTI Vision "
              "Benchmark Suite\". CVPR 2012."),
    "cityscapes": ("Cordts, M. et al. \"The Cityscapes Dataset for Semantic Urban Scene Understanding\". "
                   "CVPR 2016."),
}

SOURCE_WORDS = {
    "synthetic": "d3nav's procedural synthetic world of unstructured traffic: ray-cast 3-D scenes, no real "
                 "camera data",
    "bdd": "Bengaluru Driving Dataset-layout recordings (phone video with GPS / IMU)",
    "video": "video files with calibration and optional sensor logs",
    "kitti": "KITTI odometry sequences",
    "cityscapes": "Cityscapes-layout image sequences",
}


def licences_for(sources: list[str], declared: dict | None = None) -> tuple[Licence, dict[str, Licence]]:
    """(the dataset's licence, {source: licence}) for the source kinds of its recordings."""
    declared = dict(declared or {})
    per: dict[str, Licence] = {}
    for s in sorted(set(sources)):
        if s in declared:
            per[s] = Licence.coerce(declared[s], s)
        elif SOURCE_LICENCES.get(s) is not None:
            per[s] = SOURCE_LICENCES[s]
        else:
            per[s] = Licence("unknown", text=f"the `{s}` recordings are the builder's own and their licence was "
                                             f"not declared (declare it: licences={{'{s}': ID}}, "
                                             f"d3nav publish --license {s}=ID)")
    kinds = {(lic.id, lic.name) for lic in per.values()}
    if len(kinds) == 1:
        return next(iter(per.values())), per
    if any(lic.id == "unknown" for lic in per.values()):
        return Licence("unknown", text="some sources have no declared licence"), per
    return Licence("other", name="mixed-source-licences",
                   text="the recordings come from sources with different licences; each recording keeps "
                        "its source's licence and the most restrictive one governs the dataset as a whole"), per

