"""The paper's published numbers (final weighted MSE), to print beside ours.

Sources: Appendix Table III first row (main comparison, 40 runs); Table I (epsilon, 30 runs);
Table II (number of regions, 30 runs); Section "Inverse Model Learning" (30 runs); Table III
(components, 10 runs per row). The paper's "EffectIM" is our OutcomeIM.
"""

MAIN = {"latent": (0.0068, 0.000237), "outcome": (0.0091, 0.000234),
        "random": (0.0118, 0.000222), "object": (0.0089, 0.000230),
        "action": (0.0107, 0.000248)}

EPSILON = {0.0: {"latent": 0.007121, "outcome": 0.009238, "random": 0.011895},
           0.5: {"latent": 0.006753, "outcome": 0.009065, "random": 0.011748},
           0.7: {"latent": 0.006724, "outcome": 0.009093, "random": 0.011675},
           1.0: {"latent": 0.006819, "outcome": 0.008934, "random": 0.011766}}
EPSILON_F = {0.0: 1680.05, 0.5: 3635.97, 0.7: 3873.38, 1.0: 4291.49}

REGIONS = {2: {"latent": (0.009876, 0.000293), "outcome": (0.009090, 0.000232),
               "random": (0.010308, 0.000302)},
           3: {"latent": (0.009714, 0.000354), "outcome": (0.008502, 0.000231),
               "random": (0.011000, 0.000210)},
           4: {"latent": (0.008451, 0.000352), "outcome": (0.008391, 0.000203),
               "random": (0.011424, 0.000258)},
           5: {"latent": (0.006836, 0.000194), "outcome": (0.009195, 0.000255),
               "random": (0.011787, 0.000199)},
           6: {"latent": (0.008892, 0.000260), "outcome": (0.010928, 0.000264),
               "random": (0.012116, 0.000186)},
           7: {"latent": (0.007666, 0.000291), "outcome": (0.010956, 0.000231),
               "random": (0.012588, 0.000186)}}

INVERSE = {"latent": 0.014418, "action": 0.015498}  # the only two means the paper gives

COMPONENTS = {
    "pca": {"latent": (0.0083, 0.000321), "outcome": (0.0091, 0.000197),
            "random": (0.0117, 0.000125), "object": (0.0090, 0.000245),
            "action": (0.0108, 0.000201)},
    "ae": {"latent": (0.0078, 0.000212), "outcome": (0.0090, 0.000249),
           "random": (0.0119, 0.000184), "object": (0.0089, 0.000272),
           "action": (0.0108, 0.000151)},
    "linear": {"latent": (0.0284, 0.000225), "outcome": (0.0213, 0.000114),
               "random": (0.0232, 0.000245), "object": (0.0298, 0.000178),
               "action": (0.0259, 0.000201)},
    "kmeans": {"latent": (0.0066, 0.000213), "outcome": (0.0094, 0.000262),
               "random": (0.0119, 0.000382), "object": (0.0084, 0.000326),
               "action": (0.0106, 0.000235)},
}

# The paper's claims, checked against ours in report.md.
CLAIMS = {
    "main_order": "LatentIM has the lowest final MSE of the five methods",
    "main_significance": "after t = 50 LatentIM and OutcomeIM differ with p < 0.001",
    "epsilon": "for every epsilon LatentIM has the lowest MSE of LatentIM/OutcomeIM/RandomIM",
    "regions": "with 5, 6 and 7 regions LatentIM is significantly lowest (p < 0.001); with 2 "
               "and 3 OutcomeIM is lowest",
    "inverse": "LatentIM and ActionIM are best with inverse models",
    "components": "PCA, AE and k-means leave LatentIM best; a linear model makes every method "
                  "worse",
    "exploration_order": "LatentIM's regions' LP differ over t in [0, 139] (Kruskal-Wallis, "
                         "p < 0.01); lifting regions are learnt first",
}
