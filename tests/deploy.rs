//! The deployment artefacts held to the code they deploy: every container argument of the cluster
//! manifests is accepted by the binary's own parser, the probes point at the server's routes, and
//! the training Job covers the twelve pairs with `--resume`, every pod is hardened (non-root, read-only
//! root, no capabilities, no service-account token), and the server scales out behind a disruption
//! budget and a network policy.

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
    // The planners' models need their transition refitted to the encoder.
    assert!(args(train).contains(&"--refit".to_string()));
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

/// The pod templates of the Job and the Deployment.
fn pod_specs(documents: &[Value]) -> Vec<(&str, &Value)> {
    kind(documents, "Job")
        .into_iter()
        .chain(kind(documents, "Deployment"))
        .map(|w| {
            (
                w["metadata"]["name"].as_str().unwrap(),
                &w["spec"]["template"]["spec"],
            )
        })
        .collect()
}

#[test]
fn every_pod_runs_unprivileged_on_a_read_only_root_with_timed_probes_and_sized_memory() {
    let documents = rendered();
    let pods = pod_specs(&documents);
    assert_eq!(pods.len(), 2);
    for (name, pod) in pods {
        assert_eq!(pod["automountServiceAccountToken"], false, "{name}");
        let security = &pod["securityContext"];
        assert_eq!(security["runAsNonRoot"], true, "{name}");
        assert!(security["runAsUser"].as_u64().unwrap() > 0, "{name}");
        assert_eq!(
            security["seccompProfile"]["type"], "RuntimeDefault",
            "{name}"
        );
        let tmp_volumes: Vec<&str> = pod["volumes"]
            .as_sequence()
            .unwrap()
            .iter()
            .filter(|v| !v["emptyDir"].is_null())
            .map(|v| v["name"].as_str().unwrap())
            .collect();
        for container in pod["containers"].as_sequence().unwrap() {
            let context = &container["securityContext"];
            assert_eq!(context["allowPrivilegeEscalation"], false, "{name}");
            assert_eq!(context["readOnlyRootFilesystem"], true, "{name}");
            assert_eq!(context["capabilities"]["drop"][0], "ALL", "{name}");
            // The read-only root needs a writable /tmp for Mesa's runtime folder and cache.
            let tmp = container["volumeMounts"]
                .as_sequence()
                .unwrap()
                .iter()
                .find(|m| m["mountPath"] == "/tmp")
                .unwrap_or_else(|| panic!("{name} mounts nothing at /tmp"));
            assert!(
                tmp_volumes.contains(&tmp["name"].as_str().unwrap()),
                "{name}"
            );
            let env: Vec<String> = container["env"]
                .as_sequence()
                .unwrap()
                .iter()
                .map(|e| {
                    format!(
                        "{}={}",
                        e["name"].as_str().unwrap(),
                        e["value"].as_str().unwrap_or("")
                    )
                })
                .collect();
            assert!(
                env.iter().any(|e| e.starts_with("XDG_RUNTIME_DIR=/tmp/")),
                "{name}: {env:?}"
            );
            let image = container["image"].as_str().unwrap();
            let tag = image.rsplit_once(':').map(|(_, tag)| tag);
            assert_eq!(
                tag,
                Some(env!("CARGO_PKG_VERSION")),
                "{name}'s image {image} is not pinned to the crate's version"
            );
            let resources = &container["resources"];
            let gib = |quantity: &Value| {
                let text = quantity.as_str().unwrap();
                if let Some(g) = text.strip_suffix("Gi") {
                    g.parse::<f64>().unwrap()
                } else {
                    text.strip_suffix("Mi").unwrap().parse::<f64>().unwrap() / 1024.0
                }
            };
            let (request, limit) = (
                gib(&resources["requests"]["memory"]),
                gib(&resources["limits"]["memory"]),
            );
            // Measured peaks: about 1.1 GiB for a training pod, under 1 GiB for the server.
            assert!(
                (1.0..=2.0).contains(&request),
                "{name} requests {request} GiB"
            );
            assert!(
                limit >= request * 1.5 && limit <= 4.0,
                "{name}'s limit {limit} GiB"
            );
            for probe in ["livenessProbe", "readinessProbe", "startupProbe"] {
                if !container[probe].is_null() {
                    assert!(
                        container[probe]["timeoutSeconds"].as_u64().is_some(),
                        "{name}'s {probe} has no timeout of its own"
                    );
                }
            }
        }
    }
}

#[test]
fn the_server_scales_across_nodes_keeps_one_replica_through_disruptions_and_takes_only_http() {
    let documents = rendered();
    let deployment = kind(&documents, "Deployment")[0];
    let name = deployment["metadata"]["name"].as_str().unwrap();
    let labels = &deployment["spec"]["template"]["metadata"]["labels"];
    let selects_server =
        |selector: &Value| selector["matchLabels"] == *labels || selector["matchLabels"].is_null();
    assert!(deployment["spec"]["replicas"].as_u64().unwrap() >= 2);
    let spread = &deployment["spec"]["template"]["spec"]["topologySpreadConstraints"][0];
    assert_eq!(spread["topologyKey"], "kubernetes.io/hostname");

    let hpa = kind(&documents, "HorizontalPodAutoscaler")[0];
    assert_eq!(hpa["spec"]["scaleTargetRef"]["name"], name);
    assert!(
        hpa["spec"]["maxReplicas"].as_u64().unwrap() > hpa["spec"]["minReplicas"].as_u64().unwrap()
    );
    assert_eq!(hpa["spec"]["metrics"][0]["resource"]["name"], "cpu");

    let budget = kind(&documents, "PodDisruptionBudget")[0];
    assert!(selects_server(&budget["spec"]["selector"]));
    assert_eq!(budget["spec"]["minAvailable"], 1);

    let policies = kind(&documents, "NetworkPolicy");
    let server_policy = policies
        .iter()
        .find(|p| selects_server(&p["spec"]["podSelector"]))
        .expect("a NetworkPolicy for the server");
    let port = deployment["spec"]["template"]["spec"]["containers"][0]["ports"][0]["containerPort"]
        .as_u64()
        .unwrap();
    assert_eq!(
        server_policy["spec"]["ingress"][0]["ports"][0]["port"].as_u64(),
        Some(port)
    );
    assert_eq!(server_policy["spec"]["policyTypes"][1], "Egress");
    // The server's own drain deadline ends before the kubelet's SIGKILL.
    let server = &deployment["spec"]["template"]["spec"]["containers"][0];
    let arguments = args(server);
    let drain: u64 = arguments[arguments
        .iter()
        .position(|a| a == "--drain-timeout")
        .unwrap()
        + 1]
    .parse()
    .unwrap();
    let grace = deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
        .as_u64()
        .unwrap();
    assert!(
        drain + 5 < grace,
        "drain {drain} s + pre-stop 5 s ≥ grace {grace} s"
    );
}

#[test]
fn the_image_runs_as_a_numeric_non_root_user() {
    let dockerfile =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Dockerfile")).unwrap();
    let last_stage = dockerfile.rsplit("\nFROM ").next().unwrap();
    let user = last_stage
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("USER "))
        .expect("the runtime stage sets a USER");
    let uid: u32 = user
        .split(':')
        .next()
        .unwrap()
        .trim()
        .parse()
        .unwrap_or_else(|_| panic!("USER {user} is not numeric: runAsNonRoot cannot check a name"));
    assert!(uid > 0);
}
