#!/usr/bin/env python3
"""Regenerate deploy/k8s/components/monitoring/prometheusrule.yaml from deploy/prometheus/rules/*.yml
(scripts/check-deploy.sh --update-prometheusrule; deploy/tests checks that the two agree)."""
import deploylib as dl

if __name__ == "__main__":
    dl.PROMETHEUSRULE.write_text(dl.prometheusrule_text())
    print(f"wrote {dl.rel(dl.PROMETHEUSRULE)}")
