"""The skin-init stage's runner: initial enveloping weights from the template's influence
regions (§4.1.2), into the ``weights`` artifact with their figures."""
from __future__ import annotations

import time
from pathlib import Path

from scanfit.io.artifacts import file_hash, load_template, weights_datasets, write_artifact
from scanfit.learning import skin_weights as sw


def run(template_path: str | Path, out: str | Path) -> dict[str, float]:
    """Solve the weights for the template at ``template_path``, write ``out``; return its figures.

    Figures: max_outside_region, max_sum_error, min_weight, max_weight, max_asymmetry,
    energy_regions / energy (sum_j ||U² s_j||² of the normalised regions / of the result),
    seconds (the solve). They are also stored as root attributes of the artifact.
    """
    bundle = load_template(template_path)
    template = bundle.template
    start = time.perf_counter()
    weights = sw.skinning_weights(template.vertices, template.umbrella, bundle.influence, bundle.skeleton)
    seconds = time.perf_counter() - start
    figures = sw.weight_figures(weights, bundle.influence, template.mirror, bundle.skeleton.joint_mirror)
    figures["energy_regions"] = sw.umbrella_energy(template.umbrella, sw.normalised_regions(bundle.influence))
    figures["energy"] = sw.umbrella_energy(template.umbrella, weights)
    figures["seconds"] = seconds
    write_artifact(out, "weights", weights_datasets(weights, bundle.influence_names),
                   template_hash=bundle.hash,
                   parameters={"twist_chains": sw.TWIST_CHAINS, "nonnegative": True},
                   inputs={str(template_path): file_hash(template_path)}, attributes=figures)
    return figures
