//! The one-host transport over iceoryx2 shared memory.
//!
//! Four services under `<prefix>/control/`: `request` and `response`
//! (publish-subscribe of byte slices with a `#[repr(C)]` [`WireHeader`]) and
//! `request_ready` / `response_ready` (events that wake the other side's
//! WaitSet). A response's payload is laid out `[image | mask | metadata]`:
//! the control node renders straight into the loaned shared memory and the
//! learner reads it in place, so image bytes are never copied.
//!
//! Exactly one control node may serve a prefix (the request service allows a
//! single subscriber); a second one is refused with [`ControlError::Busy`].
//! While a client waits it wakes every [`ShmConfig::liveness_check`] to clean
//! up dead nodes and to see whether the server is still there, so a crashed
//! control node is reported as [`ControlError::PeerGone`] within about that
//! interval instead of a hang.

use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::image::SharedBytes;
use crate::server::{FrameBuffers, FrameSink};
use crate::transport::{decode, encode, ReplyFn};
use crate::{
    ClientTransport, ControlError, Encoding, Image, ImageData, ImageLayout, Incoming, Request,
    Response, ServerTransport,
};

/// The iceoryx2 service flavour: thread-safe ports, so received frames can be
/// handed to other threads (reconstruction jobs) without a copy.
pub type Flavour = ipc_threadsafe::Service;

const MAGIC: u32 = 0x5056_4957; // "PVIW"
const VERSION: u16 = 1;
/// Room kept after the pixels for a capture's metadata (poses, joints).
const META_RESERVE: usize = 16 * 1024;
/// Frames a learner may hold zero-copy at once; beyond that they are copied out.
const MAX_BORROWED: usize = 4;

/// Header of every message, in shared memory beside the payload.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("prefview::WireHeader")]
pub struct WireHeader {
    /// Always `0x50564957`; anything else is not ours.
    pub magic: u32,
    /// Protocol version; both ends must agree.
    pub version: u16,
    /// 1 for requests, 2 for responses.
    pub kind: u16,
    /// Correlates a response with its request.
    pub request_id: u64,
    /// Random id of the client that sent the request.
    pub client_id: u64,
    /// Bytes of encoded metadata at the end of the payload.
    pub meta_len: u32,
    /// Image columns, rows, row stride and encoding code (0: no image).
    pub image: WireLayout,
    /// Mask columns, rows, row stride and encoding code (0: no mask).
    pub mask: WireLayout,
}

/// An image layout as it sits in the header.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("prefview::WireLayout")]
pub struct WireLayout {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bytes per row.
    pub step: u32,
    /// [`Encoding`] code; 0 when absent.
    pub encoding: u32,
}

impl WireLayout {
    fn from_layout(l: Option<ImageLayout>) -> Self {
        l.map(|l| Self {
            width: l.width,
            height: l.height,
            step: l.step,
            encoding: l.encoding as u32,
        })
        .unwrap_or_default()
    }
    fn to_layout(self, what: &str) -> Result<Option<ImageLayout>, ControlError> {
        if self.encoding == 0 {
            return Ok(None);
        }
        let encoding = Encoding::from_code(self.encoding as u8)
            .filter(|_| self.encoding <= u8::MAX as u32)
            .ok_or_else(|| {
                ControlError::malformed(format!(
                    "{what} has unknown encoding code {}",
                    self.encoding
                ))
            })?;
        Ok(Some(ImageLayout {
            width: self.width,
            height: self.height,
            step: self.step,
            encoding,
        }))
    }
    fn len(self) -> usize {
        if self.encoding == 0 {
            0
        } else {
            self.step as usize * self.height as usize
        }
    }
}

/// Where and how big.
#[derive(Debug, Clone, PartialEq)]
pub struct ShmConfig {
    /// Service-name prefix shared by one control node and its learner, e.g.
    /// `prefview/lab1`. Two deployments (or two tests) with different prefixes never meet.
    pub prefix: String,
    /// Largest response payload expected up front, bytes; larger ones still
    /// work (the pool grows) at the cost of a reallocation.
    pub max_frame_bytes: usize,
    /// How often a waiting side looks for dead peers.
    pub liveness_check: Duration,
    /// How long a side polls for the answer before it blocks on the WaitSet
    /// (0 always blocks at once).
    pub spin: Duration,
    /// The iceoryx2 domain: the prefix of every file iceoryx2 makes in
    /// /dev/shm and under /tmp/iceoryx2 (`None`: iceoryx2's own, `iox2_`).
    /// Nodes in different domains share no file, not even the service
    /// registry; both sides of a link must name the same one.
    pub domain: Option<String>,
}

impl ShmConfig {
    /// Defaults for `prefix`: frames up to 1280×720 rgb8 + mask, liveness every 100 ms.
    pub fn new(prefix: impl Into<String>) -> Self {
        Self {
            prefix: prefix.into(),
            max_frame_bytes: 1280 * 720 * 4 + META_RESERVE,
            liveness_check: Duration::from_millis(100),
            spin: Duration::from_micros(50),
            domain: None,
        }
    }

    /// In iceoryx2 domain `domain` (a config's `domain` key: "" is iceoryx2's own).
    pub fn with_domain(self, domain: &str) -> Self {
        Self {
            domain: (!domain.is_empty()).then(|| domain.to_string()),
            ..self
        }
    }

    /// The iceoryx2 configuration of this link: its defaults, with the domain's prefix.
    fn iceoryx2(&self) -> Result<iceoryx2::config::Config, ControlError> {
        let mut c = iceoryx2::config::Config::default();
        if let Some(d) = &self.domain {
            c.global.prefix = domain_prefix(d)?;
        }
        Ok(c)
    }
}

/// The file-name prefix of iceoryx2 domain `domain`, or why it cannot be one.
fn domain_prefix(domain: &str) -> Result<FileName, ControlError> {
    FileName::new(domain.as_bytes()).map_err(|e| {
        ControlError::transport(format!(
            "iceoryx2 domain '{domain}' is not a valid file-name prefix ({e:?}): use letters, digits, '_', '-' or '.'"
        ))
    })
}

/// Checks an iceoryx2 domain name the way the link will use it (for config loading).
pub fn check_domain(domain: &str) -> Result<(), ControlError> {
    domain_prefix(domain).map(|_| ())
}

fn ice<E: std::fmt::Debug>(what: String) -> impl FnOnce(E) -> ControlError {
    move |e| ControlError::transport(format!("{what}: {e:?}"))
}

struct Services {
    node: Node<Flavour>,
    request: PubSubFactory<Flavour, [u8], WireHeader>,
    response: PubSubFactory<Flavour, [u8], WireHeader>,
    request_ready: iceoryx2::service::port_factory::event::PortFactory<Flavour>,
    response_ready: iceoryx2::service::port_factory::event::PortFactory<Flavour>,
    prefix: String,
}

impl Services {
    /// Opens (or creates) the four services with the settings both sides must agree on.
    fn open(config: &ShmConfig, role: &str) -> Result<Self, ControlError> {
        let prefix = config.prefix.trim_end_matches('/').to_string();
        let node_name =
            NodeName::new(&format!("prefview-{role}")).map_err(ice("node name".into()))?;
        // An explicit configuration: iceoryx2 then looks for no config file
        // (and prints no "No config file was loaded" at every start).
        let node = NodeBuilder::new()
            .config(&config.iceoryx2()?)
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<Flavour>()
            .map_err(ice(
                "cannot create the iceoryx2 node (is /dev/shm writable?)".into(),
            ))?;
        // A predecessor that crashed leaves its ports behind; remove them first
        // so a restarted node can take the same names.
        node.try_cleanup_dead_nodes();
        let name = |s: &str| {
            ServiceName::new(&format!("{prefix}/control/{s}")).map_err(ice(format!(
                "'{prefix}/control/{s}' is not a valid iceoryx2 service name"
            )))
        };
        let open_err = |s: &str| {
            format!("cannot open service '{prefix}/control/{s}' (a peer with another protocol version or settings?)")
        };
        let request = node
            .service_builder(&name("request")?)
            .publish_subscribe::<[u8]>()
            .user_header::<WireHeader>()
            .max_subscribers(1)
            .max_publishers(4)
            .subscriber_max_buffer_size(8)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .open_or_create()
            .map_err(ice(open_err("request")))?;
        let response = node
            .service_builder(&name("response")?)
            .publish_subscribe::<[u8]>()
            .user_header::<WireHeader>()
            .max_subscribers(4)
            .max_publishers(1)
            .subscriber_max_buffer_size(2)
            .subscriber_max_borrowed_samples(MAX_BORROWED + 1)
            .history_size(0)
            .open_or_create()
            .map_err(ice(open_err("response")))?;
        let request_ready = node
            .service_builder(&name("request_ready")?)
            .event()
            .open_or_create()
            .map_err(ice(open_err("request_ready")))?;
        let response_ready = node
            .service_builder(&name("response_ready")?)
            .event()
            .open_or_create()
            .map_err(ice(open_err("response_ready")))?;
        Ok(Self {
            node,
            request,
            response,
            request_ready,
            response_ready,
            prefix,
        })
    }

    fn server_present(&self) -> bool {
        self.request.dynamic_config().number_of_subscribers() > 0
            && self.response.dynamic_config().number_of_publishers() > 0
    }
}

fn waitset() -> Result<WaitSet<Flavour>, ControlError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Flavour>()
        .map_err(ice("cannot create a WaitSet".into()))
}

/// Waits up to `spin` for `ready()` before blocking: a wake-up through the
/// kernel costs tens of µs on a virtual machine (an idle core must be woken
/// by an inter-processor interrupt), while the answer to a request usually
/// follows within a few µs. Bounded, so an idle node never burns a core.
fn spin_until(spin: Duration, mut ready: impl FnMut() -> bool) -> bool {
    let until = Instant::now() + spin;
    loop {
        if ready() {
            return true;
        }
        if Instant::now() >= until {
            return false;
        }
        for _ in 0..64 {
            std::hint::spin_loop();
        }
    }
}

/// Blocks on the listener (and a deadline) in the WaitSet.
fn wait_for_event(
    ws: &WaitSet<Flavour>,
    listener: &Listener<Flavour>,
    timeout: Duration,
) -> Result<(), ControlError> {
    let _guard = ws
        .attach_notification(listener)
        .map_err(ice("cannot attach to the WaitSet".into()))?;
    ws.wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout)
        .map_err(ice("WaitSet wait failed".into()))?;
    // Consume the wake-ups; the data itself is in the subscriber queue.
    listener
        .try_wait(|_| {})
        .map_err(ice("listener failed".into()))?;
    Ok(())
}

// ---------------------------------------------------------------- server

/// The control node's end over iceoryx2.
pub struct ShmServer {
    services: Services,
    subscriber: Subscriber<Flavour, [u8], WireHeader>,
    publisher: Publisher<Flavour, [u8], WireHeader>,
    listener: Listener<Flavour>,
    notifier: Notifier<Flavour>,
    waitset: WaitSet<Flavour>,
    last_cleanup: Instant,
    liveness_check: Duration,
    spin: Duration,
}

impl ShmServer {
    /// Claims `config.prefix` and pre-warms the shared-memory pool.
    ///
    /// Fails with [`ControlError::Busy`] when another live control node serves the prefix.
    pub fn bind(config: &ShmConfig) -> Result<Self, ControlError> {
        let services = Services::open(config, "control")?;
        let subscriber = match services.request.subscriber_builder().buffer_size(8).create() {
            Ok(s) => s,
            Err(iceoryx2::port::subscriber::SubscriberCreateError::ExceedsMaxSupportedSubscribers) => {
                return Err(ControlError::Busy {
                    reason: format!(
                        "another control node is already serving prefix '{}'; stop it, or give this one another prefix (config key shm.prefix)",
                        services.prefix
                    ),
                })
            }
            Err(e) => return Err(ice("cannot create the request subscriber".into())(e)),
        };
        let publisher = services
            .response
            .publisher_builder()
            .initial_max_slice_len(config.max_frame_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            .create()
            .map_err(|e| match e {
                iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
                    ControlError::Busy {
                        reason: format!(
                            "another control node is already publishing on prefix '{}'",
                            services.prefix
                        ),
                    }
                }
                e => {
                    ControlError::transport(format!("cannot create the response publisher: {e:?}"))
                }
            })?;
        let listener = services
            .request_ready
            .listener_builder()
            .create()
            .map_err(ice("cannot create the request listener".into()))?;
        let notifier = services
            .response_ready
            .notifier_builder()
            .create()
            .map_err(ice("cannot create the response notifier".into()))?;
        let server = Self {
            waitset: waitset()?,
            services,
            subscriber,
            publisher,
            listener,
            notifier,
            last_cleanup: Instant::now(),
            liveness_check: config.liveness_check,
            spin: config.spin,
        };
        server.prewarm(config.max_frame_bytes);
        Ok(server)
    }

    /// The first touch of a shared-memory page costs a page fault; touch every
    /// page of the chunks we can loan now so the first capture is as fast as the rest.
    fn prewarm(&self, bytes: usize) {
        let mut held = Vec::new();
        while let Ok(mut sample) = self.publisher.loan_slice_uninit(bytes) {
            for chunk in sample.payload_mut().chunks_mut(4096) {
                chunk[0] = MaybeUninit::new(0);
            }
            held.push(sample);
        }
        tracing::debug!(
            chunks = held.len(),
            bytes,
            "pre-warmed the shared-memory pool"
        );
    }
}

impl ServerTransport for ShmServer {
    fn next_request(&mut self, timeout: Duration) -> Result<Option<Incoming>, ControlError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(sample) = self
                .subscriber
                .receive()
                .map_err(ice("cannot receive a request".into()))?
            {
                let h = *sample.user_header();
                let Some(request) = decode_request_frame(&h, &sample) else {
                    tracing::warn!(?h, "dropped a message that is not a PrefView request");
                    continue;
                };
                return Ok(Some(Incoming {
                    id: h.request_id,
                    client: h.client_id,
                    request,
                }));
            }
            if self.last_cleanup.elapsed() >= self.liveness_check {
                self.services.node.try_cleanup_dead_nodes();
                self.last_cleanup = Instant::now();
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            // A learner usually sends its next request right after the last answer.
            if spin_until(self.spin.min(left), || {
                self.subscriber.has_samples().unwrap_or(true)
            }) {
                continue;
            }
            wait_for_event(&self.waitset, &self.listener, left.min(self.liveness_check))?;
        }
    }

    fn respond(
        &mut self,
        incoming: &Incoming,
        reply: &mut ReplyFn<'_>,
    ) -> Result<(), ControlError> {
        let mut frame = ShmFrame {
            publisher: &self.publisher,
            sample: None,
            image: None,
            mask: None,
        };
        let result = reply(&mut frame);
        let meta = encode(&result)?;
        let (mut sample, image, mask, meta_at) = match frame.sample.take() {
            Some(sample) if result.is_ok() => {
                let used = frame.image.map(|l| l.len()).unwrap_or(0)
                    + frame.mask.map(|l| l.len()).unwrap_or(0);
                if used + meta.len() > sample.payload().len() {
                    return Err(ControlError::malformed(format!(
                        "capture metadata of {} bytes exceeds the {META_RESERVE} reserved",
                        meta.len()
                    )));
                }
                (sample, frame.image, frame.mask, used)
            }
            _ => {
                let sample = self
                    .publisher
                    .loan_slice_uninit(meta.len())
                    .map_err(ice("cannot loan a response".into()))?;
                (unsafe { sample.assume_init() }, None, None, 0)
            }
        };
        sample.payload_mut()[meta_at..meta_at + meta.len()].copy_from_slice(&meta);
        *sample.user_header_mut() = WireHeader {
            magic: MAGIC,
            version: VERSION,
            kind: 2,
            request_id: incoming.id,
            client_id: incoming.client,
            meta_len: meta.len() as u32,
            image: WireLayout::from_layout(image),
            mask: WireLayout::from_layout(mask),
        };
        sample
            .send()
            .map_err(ice("cannot send the response".into()))?;
        self.notifier
            .notify()
            .map_err(ice("cannot notify the learner".into()))?;
        Ok(())
    }
}

struct ShmFrame<'p> {
    publisher: &'p Publisher<Flavour, [u8], WireHeader>,
    sample: Option<iceoryx2::sample_mut::SampleMut<Flavour, [u8], WireHeader>>,
    image: Option<ImageLayout>,
    mask: Option<ImageLayout>,
}

impl FrameSink for ShmFrame<'_> {
    fn buffers(
        &mut self,
        image: ImageLayout,
        mask: Option<ImageLayout>,
    ) -> Result<FrameBuffers<'_>, ControlError> {
        if self.sample.is_some() {
            return Err(ControlError::transport(
                "FrameSink::buffers called twice for one request",
            ));
        }
        let (il, ml) = (image.len(), mask.map(|m| m.len()).unwrap_or(0));
        let sample = self
            .publisher
            .loan_slice_uninit(il + ml + META_RESERVE)
            .map_err(|e| {
                ControlError::transport(format!(
                    "cannot loan {} bytes of shared memory for a capture: {e:?}",
                    il + ml + META_RESERVE
                ))
            })?;
        // SAFETY: the pool's memory comes from a shared-memory segment the kernel
        // zero-fills on creation, and chunks are only ever written with bytes,
        // so every byte is initialised; the service writes the pixels next.
        self.sample = Some(unsafe { sample.assume_init() });
        self.image = Some(image);
        self.mask = mask;
        let payload = self.sample.as_mut().unwrap().payload_mut();
        let (img, rest) = payload.split_at_mut(il);
        Ok(FrameBuffers {
            image: img,
            mask: mask.map(|_| &mut rest[..ml]),
        })
    }
}

// ---------------------------------------------------------------- client

/// A received response kept alive in shared memory while images point into it.
struct SharedFrame {
    _sample: Sample<Flavour, [u8], WireHeader>,
    ptr: *const u8,
    len: usize,
    live: Arc<AtomicUsize>,
}

// SAFETY: the sample is Send (thread-safe flavour) and never touched again
// except to drop it; the bytes behind `ptr` are immutable once received.
unsafe impl Send for SharedFrame {}
unsafe impl Sync for SharedFrame {}

impl SharedBytes for SharedFrame {
    fn bytes(&self) -> &[u8] {
        // SAFETY: ptr/len were taken from the sample, which lives as long as self.
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }
}

impl Drop for SharedFrame {
    fn drop(&mut self) {
        self.live.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The learner's end over iceoryx2.
pub struct ShmClient {
    services: Services,
    publisher: Publisher<Flavour, [u8], WireHeader>,
    subscriber: Subscriber<Flavour, [u8], WireHeader>,
    listener: Listener<Flavour>,
    notifier: Notifier<Flavour>,
    waitset: WaitSet<Flavour>,
    client_id: u64,
    next_id: u64,
    live_frames: Arc<AtomicUsize>,
    liveness_check: Duration,
    spin: Duration,
}

impl ShmClient {
    /// Connects to the control node serving `config.prefix`, waiting up to
    /// `wait` for one to appear (logging while it waits).
    pub fn connect(config: &ShmConfig, wait: Duration) -> Result<Self, ControlError> {
        let services = Services::open(config, "learner")?;
        let publisher = services
            .request
            .publisher_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| match e {
                iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
                    ControlError::Busy {
                        reason: format!(
                            "too many learners are connected to prefix '{}'",
                            services.prefix
                        ),
                    }
                }
                e => ControlError::transport(format!("cannot create the request publisher: {e:?}")),
            })?;
        let subscriber = services
            .response
            .subscriber_builder()
            .buffer_size(2)
            .create()
            .map_err(ice("cannot create the response subscriber".into()))?;
        let listener = services
            .response_ready
            .listener_builder()
            .create()
            .map_err(ice("cannot create the response listener".into()))?;
        let notifier = services
            .request_ready
            .notifier_builder()
            .create()
            .map_err(ice("cannot create the request notifier".into()))?;
        let started = Instant::now();
        let mut said = false;
        while !services.server_present() {
            if started.elapsed() >= wait {
                return Err(ControlError::Timeout {
                    what: format!("a control node on prefix '{}' (start `control-node serve` with the same shm.prefix)", services.prefix),
                    after_ms: wait.as_millis() as u64,
                });
            }
            // A caller polling with short waits says it itself, once.
            if !said && wait >= Duration::from_secs(1) {
                tracing::info!(prefix = %services.prefix, "waiting for a control node (up to {:.0} s)", wait.as_secs_f64());
                said = true;
            }
            services.node.try_cleanup_dead_nodes();
            std::thread::sleep(Duration::from_millis(20));
        }
        let client_id = (std::process::id() as u64) << 32
            ^ started.elapsed().subsec_nanos() as u64
            ^ crate::transport::random_id();
        Ok(Self {
            waitset: waitset()?,
            services,
            publisher,
            subscriber,
            listener,
            notifier,
            client_id,
            next_id: crate::transport::first_request_id(),
            live_frames: Arc::new(AtomicUsize::new(0)),
            liveness_check: config.liveness_check,
            spin: config.spin,
        })
    }

    /// This learner speaks as `client_id` (a session's identity, kept in its
    /// directory): restarted, it still holds the arm's lease it held before.
    pub fn with_identity(mut self, client_id: u64) -> Self {
        self.client_id = client_id;
        self
    }

    fn decode_response(
        &self,
        sample: Sample<Flavour, [u8], WireHeader>,
        h: WireHeader,
    ) -> Result<Response, ControlError> {
        let (ptr, len) = {
            let p: &[u8] = &sample;
            (p.as_ptr(), p.len())
        };
        // SAFETY: the bytes live in shared memory that stays mapped while
        // `sample` lives (in this function or inside the SharedFrame below);
        // moving the Sample handle does not move them.
        let payload: &[u8] = unsafe { std::slice::from_raw_parts(ptr, len) };
        let ResponseFrame {
            reply,
            image: image_layout,
            mask: mask_layout,
        } = decode_response_frame(&h, payload)?;
        let (il, ml) = (h.image.len(), h.mask.len());
        if image_layout.is_none() && mask_layout.is_none() {
            return Ok(Response {
                reply,
                image: None,
                mask: None,
            });
        }
        let holder: Option<Arc<dyn SharedBytes>> =
            if self.live_frames.fetch_add(1, Ordering::Relaxed) < MAX_BORROWED {
                Some(Arc::new(SharedFrame {
                    _sample: sample,
                    ptr,
                    len,
                    live: self.live_frames.clone(),
                }))
            } else {
                // The learner holds many frames already: copy this one out so the
                // shared-memory slots never run dry.
                self.live_frames.fetch_sub(1, Ordering::Relaxed);
                None
            };
        let bytes = |start: usize, n: usize| match &holder {
            Some(h) => ImageData::shared(h.clone(), start, n),
            None => ImageData::from(payload[start..start + n].to_vec()),
        };
        let image = image_layout
            .map(|l| Image::new(l, bytes(0, il)))
            .transpose()?;
        let mask = mask_layout
            .map(|l| Image::new(l, bytes(il, ml)))
            .transpose()?;
        Ok(Response { reply, image, mask })
    }
}

/// A request frame's header and payload as the control node reads them:
/// `None` when the message is not a PrefView request at all (wrong magic or
/// kind), an error naming the problem when it is one but cannot be read.
/// Pure, so the fuzz target `shm_request` drives exactly this code.
pub fn decode_request_frame(
    h: &WireHeader,
    payload: &[u8],
) -> Option<Result<Request, ControlError>> {
    if h.magic != MAGIC || h.kind != 1 {
        return None;
    }
    Some(if h.version != VERSION {
        Err(ControlError::malformed(format!(
            "request has protocol version {}, this control node speaks {VERSION}",
            h.version
        )))
    } else {
        match payload.get(..h.meta_len as usize) {
            Some(meta) => decode::<Request>(meta, "request"),
            None => Err(ControlError::malformed(format!(
                "request claims {} metadata bytes, has {}",
                h.meta_len,
                payload.len()
            ))),
        }
    })
}

/// A response frame checked and its metadata decoded: the image and the mask
/// (when present) lie at `0..image.len()` and after it, each checked against
/// its layout.
#[derive(Debug)]
pub struct ResponseFrame {
    pub reply: Result<crate::Reply, ControlError>,
    pub image: Option<ImageLayout>,
    pub mask: Option<ImageLayout>,
}

/// Reads a response frame as the learner does, without touching shared
/// memory: the header's sizes come from the wire and are checked against the
/// payload before anything is sliced. Pure, for the fuzz target `shm_response`.
pub fn decode_response_frame(
    h: &WireHeader,
    payload: &[u8],
) -> Result<ResponseFrame, ControlError> {
    let image = h.image.to_layout("response image")?;
    let mask = h.mask.to_layout("response mask")?;
    let (il, ml, mlen) = (h.image.len(), h.mask.len(), h.meta_len as usize);
    let meta = response_meta_range(il, ml, mlen, payload.len())?;
    let reply = decode(&payload[meta], "response")?;
    for (what, layout, start, n) in [("image", image, 0, il), ("mask", mask, il, ml)] {
        if let Some(l) = layout {
            l.validate(n).map_err(|e| {
                ControlError::malformed(format!(
                    "response {what} at bytes {start}..{}: {e}",
                    start + n
                ))
            })?;
        }
    }
    Ok(ResponseFrame { reply, image, mask })
}

/// Where a response's metadata lies after its image and mask, checked
/// against the bytes it carries: the sizes come from the wire, so their sum
/// may overflow (a header claiming 2^32 rows of 2^32 bytes).
fn response_meta_range(
    image: usize,
    mask: usize,
    meta: usize,
    carried: usize,
) -> Result<std::ops::Range<usize>, ControlError> {
    let start = image.checked_add(mask);
    match start.and_then(|s| s.checked_add(meta).map(|e| s..e)) {
        Some(r) if r.end <= carried => Ok(r),
        _ => Err(ControlError::malformed(format!(
            "response claims {image} image + {mask} mask + {meta} metadata bytes but carries {carried}"
        ))),
    }
}

impl ClientTransport for ShmClient {
    fn call(&mut self, request: &Request, timeout: Duration) -> Result<Response, ControlError> {
        let gone = |prefix: &str| {
            ControlError::peer_gone(format!(
                "the control node on prefix '{prefix}' is gone (crashed or stopped) during '{}'",
                request.name()
            ))
        };
        if !self.services.server_present() {
            self.services.node.try_cleanup_dead_nodes();
            return Err(gone(&self.services.prefix));
        }
        let id = self.next_id;
        self.next_id += 1;
        let meta = encode(request)?;
        let sample = self
            .publisher
            .loan_slice_uninit(meta.len())
            .map_err(ice("cannot loan a request".into()))?;
        let mut sample = sample.write_from_slice(&meta);
        *sample.user_header_mut() = WireHeader {
            magic: MAGIC,
            version: VERSION,
            kind: 1,
            request_id: id,
            client_id: self.client_id,
            meta_len: meta.len() as u32,
            ..Default::default()
        };
        sample
            .send()
            .map_err(ice("cannot send the request".into()))?;
        self.notifier
            .notify()
            .map_err(ice("cannot wake the control node".into()))?;

        let started = Instant::now();
        let mut last_check = started;
        loop {
            while let Some(sample) = self
                .subscriber
                .receive()
                .map_err(ice("cannot receive a response".into()))?
            {
                let h = *sample.user_header();
                if h.magic != MAGIC
                    || h.kind != 2
                    || h.client_id != self.client_id
                    || h.request_id != id
                {
                    continue; // another client's, or a late answer to a request that timed out
                }
                if h.version != VERSION {
                    return Err(ControlError::malformed(format!(
                        "control node speaks protocol version {}, this learner {VERSION}",
                        h.version
                    )));
                }
                return self.decode_response(sample, h);
            }
            let elapsed = started.elapsed();
            if elapsed >= timeout {
                return Err(ControlError::Timeout {
                    what: format!("'{}' on prefix '{}'", request.name(), self.services.prefix),
                    after_ms: timeout.as_millis() as u64,
                });
            }
            if last_check.elapsed() >= self.liveness_check {
                self.services.node.try_cleanup_dead_nodes();
                if !self.services.server_present() {
                    return Err(gone(&self.services.prefix));
                }
                last_check = Instant::now();
            }
            let left = (timeout - elapsed).min(self.liveness_check);
            if spin_until(self.spin.min(left), || {
                self.subscriber.has_samples().unwrap_or(true)
            }) {
                continue;
            }
            wait_for_event(&self.waitset, &self.listener, left)?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_domain_is_a_file_name_prefix_or_refused_naming_the_characters() {
        assert!(check_domain("prefview_lab1_").is_ok());
        let e = check_domain("lab/1").unwrap_err().to_string();
        assert!(
            e.contains("'lab/1'") && e.contains("letters, digits"),
            "{e}"
        );
    }

    #[test]
    fn a_response_header_claiming_more_than_it_carries_is_malformed_not_a_panic() {
        assert_eq!(response_meta_range(10, 4, 6, 20).unwrap(), 14..20);
        assert_eq!(response_meta_range(0, 0, 0, 0).unwrap(), 0..0);
        let short = response_meta_range(10, 4, 7, 20).unwrap_err().to_string();
        assert!(short.contains("carries 20"), "{short}");
        // Sizes that overflow when added (step · height of two u32s each).
        let huge = (u32::MAX as usize) * (u32::MAX as usize);
        for (i, m, n) in [(huge, huge, 0), (usize::MAX, 1, 0), (1, 1, usize::MAX)] {
            let e = response_meta_range(i, m, n, 64).unwrap_err();
            assert!(matches!(e, ControlError::Malformed { .. }), "{e:?}");
        }
    }
}
