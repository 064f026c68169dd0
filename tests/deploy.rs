//! The deployment artefacts held to the code they deploy: every container argument of the cluster
//! manifests is accepted by the binary's own parser, the probes point at the server's routes, and
//! the training Job covers the twelve pairs with `--resume`.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_yaml_ng::Value;

fn k8s() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/k8s")
}

/// The rendered manifests: `kubectl kustomize` where kubectl is installed, else the resources the
/// kustomization lists, read as they are.
fn rendered() -> Vec<Value> {
    let text = match Command::new("kubectl").arg("kustomize").arg(k8s()).output() {
        Ok(out) => {
            assert!(
                out.status.success(),
                "kubectl kustomize failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            String::from_utf8(out.stdout).unwrap()
        }
        Err(_) => {
            let kustomization: Value = serde_yaml_ng::from_str(
                &std::fs::read_to_string(k8s().join("kustomization.yaml")).unwrap(),
            )
            .unwrap();
            kustomization["resources"]
                .as_sequence()
                .unwrap()
                .iter()
                .map(|r| std::fs::read_to_string(k8s().join(r.as_str().unwrap())).unwrap())
                .collect::<Vec<_>>()
                .join("\n---\n")
        }
    };
    serde_yaml_ng::Deserializer::from_str(&text)
        .map(|document| Value::deserialize(document).unwrap())
        .filter(|v| !v.is_null())
        .collect()
}

use serde::Deserialize;

fn kind<'a>(documents: &'a [Value], kind: &str) -> Vec<&'a Value> {
    documents.iter().filter(|d| d["kind"] == kind).collect()
}

fn args(container: &Value) -> Vec<String> {
    container["args"]
        .as_sequence()
        .unwrap()
        .iter()
        .map(|a| a.as_str().unwrap().to_string())
        .collect()
}

#[test]
fn every_container_argument_list_is_accepted_by_the_binary() {
    let documents = rendered();
    let mut checked = 0;
    for workload in kind(&documents, "Job")
        .into_iter()
        .chain(kind(&documents, "Deployment"))
    {
        for container in workload["spec"]["template"]["spec"]["containers"]
            .as_sequence()
            .unwrap()
        {
            let arguments = args(container);
            // Kubernetes expands `$(VAR)` from the container's environment: try every index.
            let variants: Vec<Vec<String>> = if arguments.iter().any(|a| a.contains("$(")) {
                (0..12)
                    .map(|i| {
                        arguments
                            .iter()
                            .map(|a| a.replace("$(JOB_COMPLETION_INDEX)", &i.to_string()))
                            .collect()
                    })
                    .collect()
            } else {
                vec![arguments.clone()]
            };
            for variant in variants {
                assert!(!variant.iter().any(|a| a.contains("$(")), "{variant:?}");
                if let Err(e) = shapepose::cli::check_arguments(&variant) {
                    panic!(
                        "{:?} rejects {variant:?}: {e}",
                        workload["metadata"]["name"]
                    );
                }
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 13, "twelve training pods and the server");
    // The parser is strict: a misspelt flag is caught.
    assert!(shapepose::cli::check_arguments(["serve", "--run", "/runs"]).is_err());
    assert!(shapepose::cli::check_arguments(["train", "--job-index", "3"]).is_err());
}

#[test]
fn the_job_trains_twelve_pairs_with_resume_and_the_server_has_probes() {
    let documents = rendered();
    let job = kind(&documents, "Job")[0];
    assert_eq!(job["spec"]["completionMode"], "Indexed");
    assert_eq!(job["spec"]["completions"], 12);
    let pod = &job["spec"]["template"];
    let train = &pod["spec"]["containers"][0];
    assert!(args(train).contains(&"--resume".to_string()));
    assert_eq!(
        pod["spec"]["containers"][0]["env"][0]["name"], "JOB_COMPLETION_INDEX",
        "the index must be in the container's environment for $(...) to expand"
    );
    assert_eq!(
        pod["metadata"]["annotations"]["prometheus.io/scrape"],
        "true"
    );

    let deployment = kind(&documents, "Deployment")[0];
    let server = &deployment["spec"]["template"]["spec"]["containers"][0];
    assert_eq!(server["livenessProbe"]["httpGet"]["path"], "/healthz");
    assert_eq!(server["readinessProbe"]["httpGet"]["path"], "/readyz");
    assert!(server["resources"]["requests"]["cpu"].as_str().is_some());
    assert_eq!(
        deployment["spec"]["template"]["metadata"]["annotations"]["prometheus.io/path"],
        "/metrics"
    );
    // Both workloads mount the one shared claim.
    let claims: Vec<&Value> = [pod, &deployment["spec"]["template"]]
        .iter()
        .map(|t| &t["spec"]["volumes"][0]["persistentVolumeClaim"]["claimName"])
        .collect();
    assert_eq!(claims[0], claims[1]);
    let claim = kind(&documents, "PersistentVolumeClaim")[0];
    assert_eq!(&claim["metadata"]["name"], claims[0]);
    assert_eq!(claim["spec"]["accessModes"][0], "ReadWriteMany");
}

#[test]
fn a_job_index_past_the_twelve_pairs_is_refused() {
    let out = Command::new(env!("CARGO_BIN_EXE_shapepose"))
        .args(["train", "--job-index", "12", "--runs", "/nonexistent/runs"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("expected 0 to 11"), "{stderr}");
}
