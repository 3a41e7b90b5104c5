//! The worker thread of global registrations.

use std::sync::Arc;
use std::sync::mpsc;
use std::time::Instant;

use anyhow::{Context, Result};
use fastreg_messages::Header;
use fastreg_network::{EncodedCloud, FastReg};

/// A global registration for the worker thread: the pair's features at one frame each.
pub(crate) struct Job {
    pub(crate) pair: (u32, u32),
    pub(crate) hs: Header,
    pub(crate) ht: Header,
    pub(crate) es: Arc<EncodedCloud>,
    pub(crate) et: Arc<EncodedCloud>,
}

/// A finished global registration.
pub(crate) struct Done {
    pub(crate) job: Job,
    pub(crate) ransac: std::result::Result<fastreg_registration::RegistrationResult, String>,
    /// The RANSAC inliers as (source keypoint, target keypoint).
    pub(crate) inliers: Vec<([f32; 3], [f32; 3])>,
    pub(crate) ms: f64,
}

/// The worker that runs global registrations (cross attention, matching, RANSAC: hundreds of
/// milliseconds on two cores) while the matcher loop keeps tracking every pair at frame rate. Its
/// parallel loops run on a pool of their own at lower priority (`nice`), so that tracking, on the
/// global pool, never queues behind them.
pub(crate) fn spawn_worker(fr: FastReg, nice: i32) -> Result<(mpsc::Sender<Job>, mpsc::Receiver<Done>)> {
    let (job_tx, job_rx) = mpsc::channel::<Job>();
    let (done_tx, done_rx) = mpsc::channel::<Done>();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(rayon::current_num_threads())
        .thread_name(|i| format!("global-{i}"))
        .start_handler(move |_| {
            // SAFETY: nice(2) changes the calling thread's scheduling priority only (Linux threads
            // are scheduled one by one).
            unsafe {
                libc::nice(nice);
            }
        })
        .build()
        .context("building the global registration pool")?;
    std::thread::Builder::new()
        .name("global".into())
        .spawn(move || {
            for job in job_rx {
                let t0 = Instant::now();
                let kappa = fr.cfg.ransac.max_correspondence_distance;
                let (ransac, inliers) = match pool.install(|| fr.register_encoded(&job.es, &job.et)) {
                    Ok(r) => {
                        let inliers = r.inlier_pairs(&job.es.keypoints, &job.et.keypoints, kappa);
                        (Ok(r.ransac), inliers)
                    }
                    Err(e) => (Err(format!("{e:#}")), Vec::new()),
                };
                let ms = t0.elapsed().as_secs_f64() * 1e3;
                if done_tx.send(Done { job, ransac, inliers, ms }).is_err() {
                    break;
                }
            }
        })
        .context("starting the global registration thread")?;
    Ok((job_tx, done_rx))
}
