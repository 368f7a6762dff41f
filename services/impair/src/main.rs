//! `rehab-impair --listen ADDR --upstream ADDR [--delay-ms D] [--jitter-ms J] [--loss P |
//! --gilbert-elliott PGB,PBG,LG,LB] [--rto-ms R] [--seed S] [--stats FILE] [--seconds N]`:
//! the crate doc says what it does. Prints `listening on ADDR`; writes its statistics (JSON)
//! to `--stats` every second and at the end.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{anyhow, bail, Context};
use clap::Parser;
use rehab_common::teleop::delay_line::Loss;
use rehab_impair::{Pipe, PipeStats, ProxyStats, Settings};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::Instant;

#[derive(Parser)]
#[command(about = "A TCP impairment proxy: delay, jitter and loss (as retransmission), seeded")]
struct Args {
    /// Where clients connect (port 0: any free port; the address is printed).
    #[arg(long)]
    listen: SocketAddr,
    /// Where the proxy connects on to.
    #[arg(long)]
    upstream: SocketAddr,
    /// The one-way delay, each way, ms.
    #[arg(long, default_value_t = 0.0)]
    delay_ms: f64,
    /// Uniform jitter, ± ms.
    #[arg(long, default_value_t = 0.0)]
    jitter_ms: f64,
    /// Bernoulli loss per chunk, 0–1.
    #[arg(long)]
    loss: Option<f64>,
    /// Gilbert–Elliott loss: P(good→bad),P(bad→good),loss in good,loss in bad.
    #[arg(long)]
    gilbert_elliott: Option<String>,
    /// What a lost chunk costs, ms (TCP's minimum retransmission timeout).
    #[arg(long, default_value_t = 200.0)]
    rto_ms: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where the statistics go (JSON).
    #[arg(long)]
    stats: Option<std::path::PathBuf>,
    /// Stop after this long (default: until killed).
    #[arg(long)]
    seconds: Option<f64>,
}

fn probability(v: f64, what: &str) -> anyhow::Result<f64> {
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        bail!("{what} {v}: a probability must be in [0, 1]")
    }
}

fn settings(a: &Args) -> anyhow::Result<Settings> {
    let ms = |v: f64, what: &str| -> anyhow::Result<u64> {
        if v.is_finite() && (0.0..=60_000.0).contains(&v) {
            Ok((v * 1000.0).round() as u64)
        } else {
            bail!("{what} {v}: must be in [0, 60000] ms")
        }
    };
    let loss = match (a.loss, &a.gilbert_elliott) {
        (Some(_), Some(_)) => bail!("--loss and --gilbert-elliott: give one"),
        (Some(p), None) => Loss::Bernoulli(probability(p, "--loss")?),
        (None, Some(ge)) => {
            let v: Vec<f64> = ge
                .split(',')
                .map(|x| x.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .with_context(|| {
                    format!("--gilbert-elliott {ge}: four numbers, comma-separated")
                })?;
            let [a, b, c, d] = v[..] else {
                bail!("--gilbert-elliott {ge}: four numbers, comma-separated")
            };
            Loss::GilbertElliott {
                p_good_to_bad: probability(a, "--gilbert-elliott P(good→bad)")?,
                p_bad_to_good: probability(b, "--gilbert-elliott P(bad→good)")?,
                loss_good: probability(c, "--gilbert-elliott loss in good")?,
                loss_bad: probability(d, "--gilbert-elliott loss in bad")?,
            }
        }
        (None, None) => Loss::None,
    };
    Ok(Settings {
        delay_us: ms(a.delay_ms, "--delay-ms")?,
        jitter_us: ms(a.jitter_ms, "--jitter-ms")?,
        loss,
        rto_us: ms(a.rto_ms, "--rto-ms")?,
        seed: a.seed,
    })
}

/// Reads chunks, stamps each with its due time, and hands them to the writer.
async fn carry(
    mut from: OwnedReadHalf,
    mut to: OwnedWriteHalf,
    mut pipe: Pipe,
    start: Instant,
    stats: Arc<Mutex<PipeStats>>,
) {
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(u64, Vec<u8>)>();
    let writer = tokio::spawn(async move {
        while let Some((due_us, bytes)) = rx.recv().await {
            tokio::time::sleep_until(start + Duration::from_micros(due_us)).await;
            if to.write_all(&bytes).await.is_err() {
                break;
            }
        }
        let _ = to.shutdown().await;
    });
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        let n = match from.read(&mut buf).await {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        let due = pipe.due(start.elapsed().as_micros() as u64, n);
        if let Ok(mut s) = stats.lock() {
            *s = pipe.stats;
        }
        if tx.send((due, buf[..n].to_vec())).is_err() {
            break;
        }
    }
    drop(tx);
    let _ = writer.await;
}

/// The counts of every connection's two directions, by connection.
type Ledger = Arc<Mutex<Vec<[Arc<Mutex<PipeStats>>; 2]>>>;

fn summary(settings: &Settings, ledger: &Ledger) -> ProxyStats {
    let mut out = ProxyStats {
        delay_ms: settings.delay_us as f64 / 1000.0,
        jitter_ms: settings.jitter_us as f64 / 1000.0,
        loss_rate: settings.loss.mean_rate(),
        ..ProxyStats::default()
    };
    if let Ok(conns) = ledger.lock() {
        out.connections = conns.len() as u64;
        for [up, down] in conns.iter() {
            if let (Ok(u), Ok(d)) = (up.lock(), down.lock()) {
                ProxyStats::add(&mut out.upstream, &u);
                ProxyStats::add(&mut out.downstream, &d);
            }
        }
    }
    out
}

fn write_stats(path: &Option<std::path::PathBuf>, s: &ProxyStats) {
    if let Some(p) = path {
        let tmp = p.with_extension("tmp");
        if std::fs::write(&tmp, serde_json::to_string_pretty(s).unwrap_or_default()).is_ok() {
            let _ = std::fs::rename(&tmp, p);
        }
    }
}

async fn serve(listener: TcpListener, upstream: SocketAddr, settings: Settings, ledger: Ledger) {
    let start = Instant::now();
    let mut n = 0u64;
    while let Ok((client, _)) = listener.accept().await {
        let Ok(up) = TcpStream::connect(upstream).await else {
            tracing::warn!("upstream {upstream} refused a connection");
            continue;
        };
        let _ = (client.set_nodelay(true), up.set_nodelay(true));
        let stats = [
            Arc::new(Mutex::new(PipeStats::default())),
            Arc::new(Mutex::new(PipeStats::default())),
        ];
        if let Ok(mut l) = ledger.lock() {
            l.push(stats.clone());
        }
        let (cr, cw) = client.into_split();
        let (ur, uw) = up.into_split();
        tokio::spawn(carry(
            cr,
            uw,
            Pipe::new(settings, 2 * n),
            start,
            stats[0].clone(),
        ));
        tokio::spawn(carry(
            ur,
            cw,
            Pipe::new(settings, 2 * n + 1),
            start,
            stats[1].clone(),
        ));
        n += 1;
    }
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let settings = settings(&args)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let listener = TcpListener::bind(args.listen).await.with_context(|| format!("--listen {}", args.listen))?;
        println!("listening on {}", listener.local_addr()?);
        let ledger: Ledger = Arc::default();
        tokio::spawn(serve(listener, args.upstream, settings, ledger.clone()));
        let until = args.seconds.map(|s| Instant::now() + Duration::from_secs_f64(s.max(0.0)));
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).map_err(|e| anyhow!("SIGTERM: {e}"))?;
        loop {
            tokio::select! {
                _ = tick.tick() => write_stats(&args.stats, &summary(&settings, &ledger)),
                _ = term.recv() => break,
                _ = tokio::signal::ctrl_c() => break,
                _ = async { match until { Some(u) => tokio::time::sleep_until(u).await, None => std::future::pending().await } } => break,
            }
        }
        write_stats(&args.stats, &summary(&settings, &ledger));
        Ok(())
    })
}
