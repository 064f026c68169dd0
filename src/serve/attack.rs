//! `shapepose bench attack`: hostile clients against the real `shapepose serve` binary, started as
//! a child process on loopback so that its resident memory is its own. Each attack is a row of a
//! Markdown table: what was sent, what came back, the server's resident-memory peak while it ran
//! (sampled every 50 ms from `/proc`), and the slowest `/healthz` answer meanwhile (a fresh
//! connection every 200 ms, as a liveness probe makes). Then the idle memory after it all, and the
//! time from SIGTERM to exit with clients that never finish their headers.

use std::fmt;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};
use base64::Engine;
use serde_json::json;
use std::io::{Read, Write};
use std::net::TcpStream;

use super::load::resident_mib_of;
use crate::mesh::procedural::Category;

/// What `bench attack` runs (its command-line arguments).
#[derive(Debug, Clone, clap::Args)]
pub struct AttackOptions {
    /// Runs folder served (its can VAEsp and can GQN are attacked).
    #[arg(long, default_value = "models")]
    pub runs: PathBuf,
    /// Seconds each flood lasts.
    #[arg(long, default_value_t = 20.0)]
    pub flood_seconds: f64,
    /// Concurrent clients of the floods.
    #[arg(long, default_value_t = 32)]
    pub clients: usize,
}

/// One attack's row.
struct Row {
    attack: String,
    answer: String,
    peak_mib: f64,
    slowest_health_ms: f64,
}

/// The measured figures.
#[derive(Default)]
pub struct AttackReport {
    rows: Vec<Row>,
    lines: Vec<String>,
}

impl fmt::Display for AttackReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "| attack | answer | server RSS peak | slowest /healthz meanwhile |"
        )?;
        writeln!(f, "| --- | --- | --- | --- |")?;
        for row in &self.rows {
            writeln!(
                f,
                "| {} | {} | {:.0} MiB | {:.0} ms |",
                row.attack, row.answer, row.peak_mib, row.slowest_health_ms
            )?;
        }
        for line in &self.lines {
            writeln!(f, "{line}")?;
        }
        Ok(())
    }
}

/// The server under attack: the binary itself, as a child process.
struct Target {
    child: Child,
    address: SocketAddr,
}

impl Target {
    fn start(options: &AttackOptions) -> Result<Self> {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port();
        let address: SocketAddr = format!("127.0.0.1:{port}").parse()?;
        let child = Command::new(std::env::current_exe()?)
            .args(["serve", "--runs"])
            .arg(&options.runs)
            .args(["--addr", &address.to_string()])
            .env("RUST_LOG", "error")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .context("cannot start the server")?;
        let mut target = Self { child, address };
        let deadline = Instant::now() + Duration::from_secs(120);
        while std::net::TcpStream::connect(address).is_err() {
            if let Some(status) = target.child.try_wait()? {
                bail!("the server exited with {status} before it listened");
            }
            ensure!(Instant::now() < deadline, "the server never listened");
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(target)
    }

    fn resident_mib(&self) -> f64 {
        resident_mib_of(self.child.id())
    }

    /// SIGTERM, then the time until the process exited.
    fn terminate(&mut self) -> Result<Duration> {
        let started = Instant::now();
        // SAFETY: sending a signal to this process's own child.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        loop {
            if self.child.try_wait()?.is_some() {
                return Ok(started.elapsed());
            }
            ensure!(
                started.elapsed() < Duration::from_secs(180),
                "the server did not exit within 180 s of SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Target {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Samples the server's memory and health while an attack runs.
struct Watch {
    stop: Arc<AtomicBool>,
    task: tokio::task::JoinHandle<(f64, f64)>,
}

impl Watch {
    fn start(target: &Target) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let (pid, address) = (target.child.id(), target.address);
        let flag = stop.clone();
        let task = tokio::spawn(async move {
            let (mut peak, mut slowest) = (0.0f64, 0.0f64);
            let mut last_probe = Instant::now() - Duration::from_secs(1);
            while !flag.load(Ordering::Relaxed) {
                peak = peak.max(resident_mib_of(pid));
                if last_probe.elapsed() >= Duration::from_millis(200) {
                    last_probe = Instant::now();
                    slowest = slowest.max(health_ms(address).await);
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            (peak, slowest)
        });
        Self { stop, task }
    }

    async fn finish(self, attack: &str, answer: String) -> Row {
        self.stop.store(true, Ordering::Relaxed);
        let (peak_mib, slowest_health_ms) = self.task.await.unwrap_or((f64::NAN, f64::NAN));
        Row {
            attack: attack.to_string(),
            answer,
            peak_mib,
            slowest_health_ms,
        }
    }
}

/// Milliseconds for `/healthz` on a fresh connection (10 s: no answer).
async fn health_ms(address: SocketAddr) -> f64 {
    tokio::task::spawn_blocking(move || {
        let started = Instant::now();
        let probe = || -> Option<()> {
            let timeout = Duration::from_secs(10);
            let mut stream = TcpStream::connect_timeout(&address, timeout).ok()?;
            stream.set_read_timeout(Some(timeout)).ok()?;
            stream
                .write_all(b"GET /healthz HTTP/1.1\r\nHost: probe\r\nConnection: close\r\n\r\n")
                .ok()?;
            let mut answer = Vec::new();
            stream.read_to_end(&mut answer).ok()?;
            answer.starts_with(b"HTTP/1.1 200").then_some(())
        };
        match probe() {
            Some(()) => started.elapsed().as_secs_f64() * 1000.0,
            None => 10_000.0,
        }
    })
    .await
    .unwrap_or(10_000.0)
}

/// A 120×120 JPEG whose header is patched to claim 8192×8192, cut 20 bytes after its scan began:
/// a few hundred bytes that a permissive decoder turns into a 64-megapixel image.
fn jpeg_bomb() -> Result<Vec<u8>> {
    let image = image::RgbImage::from_pixel(120, 120, image::Rgb([128, 128, 128]));
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 50).encode_image(&image)?;
    let sof = jpeg
        .windows(2)
        .position(|w| w == [0xFF, 0xC0])
        .context("no baseline frame header")?;
    jpeg[sof + 5..sof + 9].copy_from_slice(&[0x20, 0x00, 0x20, 0x00]);
    let scan = jpeg
        .windows(2)
        .position(|w| w == [0xFF, 0xDA])
        .context("no scan")?;
    jpeg.truncate(scan + 20);
    Ok(jpeg)
}

/// A zero-filled 8192×8192 RGBA PNG (about 260 KB of deflate; 256 MiB decoded).
fn png_bomb() -> Result<Vec<u8>> {
    let mut png = Vec::new();
    image::DynamicImage::ImageRgba8(image::RgbaImage::new(8192, 8192))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(png)
}

/// A valid PNG of `side`² pixels of seeded noise (which PNG cannot compress): 1400² is 5.9 MB, a
/// 7.8 MB JSON body.
pub fn noise_png(side: u32) -> Result<Vec<u8>> {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let image = image::RgbImage::from_fn(side, side, |_, _| {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let [r, g, b, ..] = state.to_le_bytes();
        image::Rgb([r, g, b])
    });
    let mut png = Vec::new();
    image.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
    Ok(png)
}

/// The JSON body of an encode request for `image` (built once, then shared by every send).
fn encode_body(image: &[u8]) -> axum::body::Bytes {
    let image = base64::engine::general_purpose::STANDARD.encode(image);
    axum::body::Bytes::from(json!({ "image": image }).to_string())
}

/// Status counts of a set of answers, e.g. `400 ×64, 503 ×12`.
fn tally(statuses: &[u16]) -> String {
    let mut counts = std::collections::BTreeMap::<u16, usize>::new();
    for s in statuses {
        *counts.entry(*s).or_default() += 1;
    }
    counts
        .iter()
        .map(|(s, n)| {
            if *s == 0 {
                format!("no answer ×{n}")
            } else {
                format!("{s} ×{n}")
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// Runs every attack and returns the table.
pub fn run(options: &AttackOptions) -> Result<AttackReport> {
    ensure!(options.clients >= 1, "--clients must be at least 1");
    ensure!(
        options.flood_seconds.is_finite() && options.flood_seconds > 0.0,
        "--flood-seconds must be positive"
    );
    super::connections::raise_open_file_limit();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(attacks(options))
}

async fn attacks(options: &AttackOptions) -> Result<AttackReport> {
    let mut report = AttackReport::default();
    let target = Target::start(options)?;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let fresh_mib = target.resident_mib();
    let base = format!("http://{}", target.address);
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()?;
    let encode_url = format!("{base}/v1/models/{}/vaesp/encode", Category::Can.name());
    let view = client
        .post(format!("{base}/v1/render"))
        .json(&json!({"category": "can", "instance": 1000, "azimuth": 30.0, "elevation": 20.0}))
        .send()
        .await?
        .error_for_status()
        .context("the server cannot render (is a can VAEsp under --runs?)")?
        .bytes()
        .await?
        .to_vec();
    let mut arena = Arena {
        target,
        client,
        base,
        encode_url,
        view,
    };
    decompression_bombs(&arena, options, &mut report).await?;
    slow_headers(&arena, &mut report).await?;
    silent_connections(&arena, &mut report).await?;
    oversized_bodies(&arena, &mut report).await?;
    large_encodes(&arena, &mut report).await?;
    abandoned_plans(&arena, &mut report).await?;
    let target = &mut arena.target;

    // Idle memory, after the trim interval.
    tokio::time::sleep(Duration::from_secs(15)).await;
    let idle_mib = target.resident_mib();
    report.lines.push(format!(
        "\nresident memory: {fresh_mib:.0} MiB fresh (models loaded), {idle_mib:.0} MiB idle 15 s after the attacks ({:.2}×)",
        idle_mib / fresh_mib
    ));

    // SIGTERM with 20 clients that never finish their headers.
    let mut holders = Vec::new();
    for _ in 0..20 {
        let mut stream = TcpStream::connect(target.address)?;
        stream.write_all(b"POST /v1/render HTTP/1.1\r\nHost: x\r\n")?;
        holders.push(stream);
    }
    let took = target.terminate()?;
    report.lines.push(format!(
        "SIGTERM to exit with 20 clients holding unfinished headers: {:.1} s (they are closed at the 10 s header timeout; the drain deadline is 65 s)",
        took.as_secs_f64()
    ));
    drop(holders);
    Ok(report)
}

/// What every attack needs: the server under attack, a client, its address as a URL, the
/// encode route of the can VAEsp and a valid view to encode.
struct Arena {
    target: Target,
    client: reqwest::Client,
    base: String,
    encode_url: String,
    view: Vec<u8>,
}

/// One of each decompression bomb, then a flood of both with a normal client meanwhile.
async fn decompression_bombs(
    arena: &Arena,
    options: &AttackOptions,
    report: &mut AttackReport,
) -> Result<()> {
    let Arena {
        target,
        client,
        encode_url,
        view,
        ..
    } = arena;
    let (jpeg, png) = (jpeg_bomb()?, png_bomb()?);

    // One of each bomb.
    for (what, bomb) in [
        (
            format!(
                "{}-byte JPEG claiming 8192², cut 20 bytes into its scan",
                jpeg.len()
            ),
            &jpeg,
        ),
        (
            format!("{} KB zero-filled 8192² RGBA PNG", png.len() / 1000),
            &png,
        ),
    ] {
        let watch = Watch::start(target);
        let started = Instant::now();
        let status = client
            .post(encode_url.as_str())
            .header("content-type", "application/json")
            .body(encode_body(bomb))
            .send()
            .await?
            .status();
        let answer = format!(
            "{} in {:.0} ms",
            status.as_u16(),
            started.elapsed().as_secs_f64() * 1000.0
        );
        report.rows.push(watch.finish(&what, answer).await);
    }

    // A flood of both bombs, with a normal client meanwhile.
    let watch = Watch::start(target);
    let until = Instant::now() + Duration::from_secs_f64(options.flood_seconds);
    let bombs = Arc::new([encode_body(&jpeg), encode_body(&png)]);
    let flooders: Vec<_> = (0..options.clients)
        .map(|i| {
            let (client, url, bombs) = (client.clone(), encode_url.clone(), bombs.clone());
            tokio::spawn(async move {
                let mut statuses = Vec::new();
                let mut n = i;
                while Instant::now() < until {
                    let sent = client
                        .post(&url)
                        .header("content-type", "application/json")
                        .body(bombs[n % 2].clone())
                        .send()
                        .await;
                    statuses.push(sent.map_or(0, |r| r.status().as_u16()));
                    n += 1;
                }
                statuses
            })
        })
        .collect();
    let view_body = encode_body(view);
    let mut normal = Vec::new();
    while Instant::now() < until {
        let started = Instant::now();
        let status = client
            .post(encode_url.as_str())
            .header("content-type", "application/json")
            .body(view_body.clone())
            .send()
            .await
            .map_or(0, |r| r.status().as_u16());
        normal.push((status, started.elapsed().as_secs_f64() * 1000.0));
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut statuses = Vec::new();
    for flooder in flooders {
        statuses.extend(flooder.await?);
    }
    let mut latencies: Vec<f64> = normal.iter().map(|(_, ms)| *ms).collect();
    latencies.sort_by(f64::total_cmp);
    let p99 = latencies[(latencies.len() * 99 / 100).min(latencies.len() - 1)];
    let normal_ok = normal.iter().filter(|(s, _)| *s == 200).count();
    let row = watch
        .finish(
            &format!(
                "{} clients looping both bombs for {:.0} s",
                options.clients, options.flood_seconds
            ),
            format!(
                "{}; a normal encode meanwhile: {normal_ok} of {} answered 200, p99 {p99:.0} ms",
                tally(&statuses),
                normal.len()
            ),
        )
        .await;
    report.rows.push(row);
    Ok(())
}

/// Slowloris: 200 connections sending their headers at a byte a second.
async fn slow_headers(arena: &Arena, report: &mut AttackReport) -> Result<()> {
    let target = &arena.target;
    // Slowloris: 200 connections sending their headers at a byte a second.
    let watch = Watch::start(target);
    let address = target.address;
    let cut = tokio::task::spawn_blocking(move || {
        let slow: Vec<_> = (0..200)
            .map(|_| {
                std::thread::spawn(move || {
                    let mut stream = TcpStream::connect(address).ok()?;
                    let started = Instant::now();
                    let request = b"GET /healthz HTTP/1.1\r\nHost: slowloris\r\nX-Padding: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa\r\n\r\n";
                    for byte in request.iter().take(30) {
                        if stream.write_all(&[*byte]).is_err() {
                            return Some(started.elapsed().as_secs_f64());
                        }
                        std::thread::sleep(Duration::from_secs(1));
                    }
                    None
                })
            })
            .collect();
        slow.into_iter()
            .filter_map(|t| t.join().ok().flatten())
            .collect::<Vec<f64>>()
    })
    .await?;
    let answer = match cut.iter().copied().reduce(f64::max) {
        Some(latest) => format!(
            "{} of 200 closed by the server, the last after {latest:.0} s",
            cut.len()
        ),
        None => "none closed within 30 s".to_string(),
    };
    report.rows.push(
        watch
            .finish("200 slowloris connections at 1 byte/s", answer)
            .await,
    );
    Ok(())
}

/// 1,100 silent connections: more than the usual soft limit of 1,024 descriptors.
async fn silent_connections(arena: &Arena, report: &mut AttackReport) -> Result<()> {
    let target = &arena.target;
    // 1,100 silent connections: more than the usual soft limit of 1,024 descriptors.
    let watch = Watch::start(target);
    let mut silent = Vec::new();
    for _ in 0..1100 {
        if let Ok(stream) = TcpStream::connect(target.address) {
            silent.push(stream);
        }
    }
    tokio::time::sleep(Duration::from_secs(12)).await;
    let closed = silent
        .iter_mut()
        .filter(|stream| {
            let mut byte = [0u8; 1];
            stream.set_nonblocking(true).is_ok() && matches!((&**stream).read(&mut byte), Ok(0))
        })
        .count();
    let opened = silent.len();
    drop(silent);
    report.rows.push(
        watch
            .finish(
                &format!("{opened} silent connections"),
                format!("{closed} closed by the server within 12 s"),
            )
            .await,
    );
    Ok(())
}

/// A declared body of 1 GB, and a body trickled at a byte a second.
async fn oversized_bodies(arena: &Arena, report: &mut AttackReport) -> Result<()> {
    let target = &arena.target;
    // A declared body of 1 GB, and a body trickled at a byte a second.
    let watch = Watch::start(target);
    let started = Instant::now();
    let huge = raw_answer(
        target.address,
        b"POST /v1/models/can/vaesp/encode HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000000000\r\n\r\n{",
        None,
    )
    .await;
    report.rows.push(
        watch
            .finish(
                "Content-Length: 1,000,000,000",
                format!(
                    "{} in {:.0} ms",
                    huge,
                    started.elapsed().as_secs_f64() * 1000.0
                ),
            )
            .await,
    );
    let watch = Watch::start(target);
    let started = Instant::now();
    let trickled = raw_answer(
        target.address,
        b"POST /v1/models/can/vaesp/encode HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n",
        Some(Duration::from_secs(1)),
    )
    .await;
    report.rows.push(
        watch
            .finish(
                "a 100-byte body sent at 1 byte/s",
                format!(
                    "{} after {:.0} s",
                    trickled,
                    started.elapsed().as_secs_f64()
                ),
            )
            .await,
    );
    Ok(())
}

/// 400 concurrent encodes of 7.8 MB bodies.
async fn large_encodes(arena: &Arena, report: &mut AttackReport) -> Result<()> {
    let Arena {
        target,
        client,
        encode_url,
        ..
    } = arena;
    // 400 concurrent encodes of 7.8 MB bodies.
    let large = noise_png(1400)?;
    let body = encode_body(&large);
    let watch = Watch::start(target);
    let sends: Vec<_> = (0..400)
        .map(|_| {
            let (client, url, body) = (client.clone(), encode_url.clone(), body.clone());
            tokio::spawn(async move {
                client
                    .post(&url)
                    .header("content-type", "application/json")
                    .body(body)
                    .send()
                    .await
                    .map_or(0, |r| r.status().as_u16())
            })
        })
        .collect();
    let mut statuses = Vec::new();
    for send in sends {
        statuses.push(send.await?);
    }
    report.rows.push(
        watch
            .finish(
                &format!(
                    "400 concurrent encodes of {:.1} MB bodies",
                    body.len() as f64 / 1e6
                ),
                tally(&statuses),
            )
            .await,
    );
    Ok(())
}

/// The GQN: a plan it could never finish in time, and one abandoned half-way.
async fn abandoned_plans(arena: &Arena, report: &mut AttackReport) -> Result<()> {
    let Arena {
        target,
        client,
        base,
        view,
        ..
    } = arena;
    // The GQN: a plan it could never finish in time, and one abandoned half-way.
    let gqn_plan = format!("{base}/v1/models/can/gqn/plan");
    let plan_body = |candidates: u32| {
        let image = base64::engine::general_purpose::STANDARD.encode(view);
        json!({"image": image, "preferredImage": image, "candidates": candidates})
    };
    let watch = Watch::start(target);
    let refused = client
        .post(&gqn_plan)
        .json(&plan_body(100_000))
        .send()
        .await?
        .status();
    let abandoned = tokio::time::timeout(
        Duration::from_secs(1),
        client.post(&gqn_plan).json(&plan_body(10_000)).send(),
    )
    .await;
    let started = Instant::now();
    let after = client
        .post(&gqn_plan)
        .json(&plan_body(10))
        .send()
        .await?
        .status();
    let after_ms = started.elapsed().as_secs_f64() * 1000.0;
    report.rows.push(
        watch
            .finish(
                "GQN plan of 100,000 candidates; then one of 10,000 abandoned after 1 s",
                format!(
                    "{}; {}; a 10-candidate plan just after: {} in {after_ms:.0} ms",
                    refused.as_u16(),
                    if abandoned.is_err() {
                        "abandoned"
                    } else {
                        "answered within 1 s"
                    },
                    after.as_u16()
                ),
            )
            .await,
    );
    Ok(())
}

/// Sends `head` on a raw connection, then (with `trickle`) one byte per interval of a body, and
/// returns the status line of the answer.
async fn raw_answer(address: SocketAddr, head: &'static [u8], trickle: Option<Duration>) -> String {
    let exchange = move || -> Option<String> {
        let mut stream = TcpStream::connect(address).ok()?;
        stream
            .set_read_timeout(Some(Duration::from_secs(120)))
            .ok()?;
        stream.write_all(head).ok()?;
        if let Some(interval) = trickle {
            let mut writer = stream.try_clone().ok()?;
            std::thread::spawn(move || {
                for _ in 0..100 {
                    std::thread::sleep(interval);
                    if writer.write_all(b" ").is_err() {
                        break;
                    }
                }
            });
        }
        let mut answer = Vec::new();
        let _ = stream.read_to_end(&mut answer);
        let answer = String::from_utf8_lossy(&answer);
        let line = answer.lines().next()?.trim_start_matches("HTTP/1.1 ");
        Some(line.to_string())
    };
    tokio::task::spawn_blocking(exchange)
        .await
        .ok()
        .flatten()
        .unwrap_or_else(|| "no answer within 120 s".to_string())
}
