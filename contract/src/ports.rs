//! Each role's ports under one prefix, opened in one place: the plant's, the controller's
//! and the supervisor's, with the buffers the contract gives each, plus the fake supervisor
//! and controller that plant conformance and the driver's tests play, and the fake plant and
//! supervisor that controller conformance and `replay` play. Nothing outside this crate
//! builds an iceoryx2 port of the contract.

use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use crate::session::{PlantFault, Session, SessionReply};
use crate::{event, node, pubsub, pubsub_buffered, topic, Command, Ipc, StateSample, Telemetry, TorqueSample, Wake};

pub type Publisher<T> = iceoryx2::port::publisher::Publisher<Ipc, T, ()>;
pub type Subscriber<T> = iceoryx2::port::subscriber::Subscriber<Ipc, T, ()>;
pub type EventListener = iceoryx2::port::listener::Listener<Ipc>;

/// Torques a plant's subscriber holds: two controllers answer each state, and a plant takes
/// them every cycle.
const PLANT_TORQUE_BUFFER: usize = 16;
/// Sessions and replies held: one is offered at a time.
const SESSION_BUFFER: usize = 4;
/// How often a session not yet answered is offered again: the session service keeps no
/// history, and a plant may subscribe to it after its command subscriber.
pub const SESSION_REOFFER: Duration = Duration::from_millis(250);
/// Commands a peer holds between two looks (a burst of drills and case switches).
const COMMAND_BUFFER: usize = 64;

/// Why a role's ports could not be opened: the port or service, and iceoryx2's words.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what}: {detail}")]
pub struct PortError {
    pub what: String,
    pub detail: String,
}

fn port_error(what: impl Into<String>) -> impl FnOnce(&dyn std::fmt::Debug) -> PortError {
    let what = what.into();
    move |e| PortError { what, detail: format!("{e:?}") }
}

fn opened<T>(result: Result<T, Box<dyn core::error::Error>>, what: &str) -> Result<T, PortError> {
    result.map_err(|e| PortError { what: what.to_owned(), detail: e.to_string() })
}

macro_rules! port {
    ($builder:expr, $what:expr) => {
        $builder.create().map_err(|e| port_error($what)(&e))
    };
}

fn publisher<T: ZeroCopySend + core::fmt::Debug + 'static>(
    node: &Node<Ipc>,
    prefix: &str,
    topic: &str,
) -> Result<Publisher<T>, PortError> {
    port!(opened(pubsub::<T>(node, prefix, topic), topic)?.publisher_builder(), format!("{topic} publisher"))
}

fn subscriber<T: ZeroCopySend + core::fmt::Debug + 'static>(
    node: &Node<Ipc>,
    prefix: &str,
    topic: &str,
    buffer: usize,
) -> Result<Subscriber<T>, PortError> {
    let service = opened(pubsub::<T>(node, prefix, topic), topic)?;
    port!(service.subscriber_builder().buffer_size(buffer), format!("{topic} subscriber"))
}

/// The `fault` service's ports: small buffers ([`crate::SMALL_BUFFER`]).
fn fault_publisher(node: &Node<Ipc>, prefix: &str) -> Result<Publisher<PlantFault>, PortError> {
    let service = opened(pubsub_buffered::<PlantFault>(node, prefix, topic::FAULT, crate::SMALL_BUFFER), topic::FAULT)?;
    port!(service.publisher_builder(), "fault publisher")
}

fn fault_subscriber(node: &Node<Ipc>, prefix: &str) -> Result<Subscriber<PlantFault>, PortError> {
    let service = opened(pubsub_buffered::<PlantFault>(node, prefix, topic::FAULT, crate::SMALL_BUFFER), topic::FAULT)?;
    port!(service.subscriber_builder().buffer_size(crate::SMALL_BUFFER), "fault subscriber")
}

fn listener(node: &Node<Ipc>, prefix: &str, topic: &str) -> Result<EventListener, PortError> {
    port!(opened(event(node, prefix, topic), topic)?.listener_builder(), format!("{topic} listener"))
}

/// The command service, kept to count its peers: a plant reads "the supervisor is gone" off
/// its publishers, a supervisor "the plant is up" off its subscribers.
pub struct Commands {
    service: PortFactory<Ipc, Command, ()>,
}

impl Commands {
    fn open(node: &Node<Ipc>, prefix: &str) -> Result<Self, PortError> {
        Ok(Self { service: opened(pubsub::<Command>(node, prefix, topic::COMMAND), "service command")? })
    }

    pub fn publishers(&self) -> usize {
        use iceoryx2::service::port_factory::PortFactory as _;
        self.service.dynamic_config().number_of_publishers()
    }

    pub fn subscribers(&self) -> usize {
        use iceoryx2::service::port_factory::PortFactory as _;
        self.service.dynamic_config().number_of_subscribers()
    }
}

/// A plant's ports: states out, torques in, the session, commands, and the two events.
pub struct PlantPorts {
    pub states: Publisher<StateSample>,
    pub torques: Subscriber<TorqueSample>,
    pub sessions: Subscriber<Session>,
    pub replies: Publisher<SessionReply>,
    pub faults: Publisher<PlantFault>,
    pub commands: Subscriber<Command>,
    pub command_service: Commands,
    pub state_ready: Wake,
    /// Present where the plant blocks on torques; a spinning plant polls, and a controller
    /// then notifies nobody.
    pub torque_ready: Option<EventListener>,
    // Last: the ports above close before their node.
    pub node: Node<Ipc>,
}

impl PlantPorts {
    pub fn open(prefix: &str, listen_for_torques: bool) -> Result<Self, PortError> {
        Self::open_subscribing(prefix, listen_for_torques, Duration::ZERO)
    }

    /// As [`PlantPorts::open`], with the session subscriber opened `session_late` after the
    /// command subscriber instead of before it, as a plant written by hand may do: what the
    /// supervisor's re-offer of the session is tested against.
    pub fn open_subscribing(prefix: &str, listen_for_torques: bool, session_late: Duration) -> Result<Self, PortError> {
        let node = opened(node("plant"), "node plant")?;
        let states = publisher(&node, prefix, topic::STATE)?;
        let torques = subscriber(&node, prefix, topic::TORQUE, PLANT_TORQUE_BUFFER)?;
        let early = session_late.is_zero();
        let sessions_now = early.then(|| subscriber(&node, prefix, topic::SESSION, SESSION_BUFFER)).transpose()?;
        let replies = publisher(&node, prefix, topic::SESSION_REPLY)?;
        let faults = fault_publisher(&node, prefix)?;
        let state_ready = opened(Wake::new(&node, prefix, topic::STATE_READY, false), topic::STATE_READY)?;
        let torque_ready = listen_for_torques.then(|| listener(&node, prefix, topic::TORQUE_READY)).transpose()?;
        let command_service = Commands::open(&node, prefix)?;
        // Subscribed last: the supervisor counts command subscribers to know the plant is up.
        let commands =
            port!(command_service.service.subscriber_builder().buffer_size(COMMAND_BUFFER), "command subscriber")?;
        let sessions = match sessions_now {
            Some(sessions) => sessions,
            None => {
                std::thread::sleep(session_late);
                subscriber(&node, prefix, topic::SESSION, SESSION_BUFFER)?
            }
        };
        Ok(Self {
            states,
            torques,
            sessions,
            replies,
            faults,
            commands,
            command_service,
            state_ready,
            torque_ready,
            node,
        })
    }

    /// Whether the supervisor's command publisher is there (a plant stops safely without it).
    pub fn supervisor_present(&self) -> bool {
        self.command_service.publishers() > 0
    }
}

/// A controller's ports: states in, torques and telemetry out, commands (drills), events.
pub struct ControllerPorts {
    pub states: Subscriber<StateSample>,
    pub torques: Publisher<TorqueSample>,
    pub telemetry: Publisher<Telemetry>,
    pub commands: Subscriber<Command>,
    /// Present where the controller blocks on states.
    pub state_ready: Option<EventListener>,
    pub torque_ready: Wake,
    pub node: Node<Ipc>,
}

impl ControllerPorts {
    /// `name` is the node's (primary or standby); `state_buffer` the states held through a
    /// stall; `notify_always` notifies torque-ready with no listener (the benchmark's old way).
    pub fn open(
        name: &str,
        prefix: &str,
        state_buffer: usize,
        listen_for_states: bool,
        notify_always: bool,
    ) -> Result<Self, PortError> {
        let node = opened(node(name), "node controller")?;
        let states = subscriber(&node, prefix, topic::STATE, state_buffer)?;
        let torques = publisher(&node, prefix, topic::TORQUE)?;
        let telemetry = publisher(&node, prefix, topic::TELEMETRY)?;
        let state_ready = listen_for_states.then(|| listener(&node, prefix, topic::STATE_READY)).transpose()?;
        let torque_ready = opened(Wake::new(&node, prefix, topic::TORQUE_READY, notify_always), topic::TORQUE_READY)?;
        let commands = subscriber(&node, prefix, topic::COMMAND, COMMAND_BUFFER)?;
        Ok(Self { states, torques, telemetry, commands, state_ready, torque_ready, node })
    }
}

/// The supervisor's ports: it hears states and telemetry, sends the session and commands,
/// and creates every service of the prefix, so that the peers open them with its QoS.
pub struct SupervisorPorts {
    pub states: Subscriber<StateSample>,
    pub telemetry: Subscriber<Telemetry>,
    pub commands: Publisher<Command>,
    pub command_service: Commands,
    pub sessions: Publisher<Session>,
    pub replies: Subscriber<SessionReply>,
    pub faults: Subscriber<PlantFault>,
    pub node: Node<Ipc>,
}

impl SupervisorPorts {
    /// `node` is the caller's (the supervisor handles termination signals through it);
    /// `buffer` the samples held between two drains.
    pub fn open(node: Node<Ipc>, prefix: &str, buffer: usize) -> Result<Self, PortError> {
        let states = subscriber(&node, prefix, topic::STATE, buffer)?;
        let telemetry = subscriber(&node, prefix, topic::TELEMETRY, buffer)?;
        let command_service = Commands::open(&node, prefix)?;
        let commands = port!(command_service.service.publisher_builder(), "command publisher")?;
        let sessions = publisher(&node, prefix, topic::SESSION)?;
        let replies = subscriber(&node, prefix, topic::SESSION_REPLY, SESSION_BUFFER)?;
        let faults = fault_subscriber(&node, prefix)?;
        opened(pubsub::<TorqueSample>(&node, prefix, topic::TORQUE), topic::TORQUE)?;
        opened(event(&node, prefix, topic::STATE_READY), topic::STATE_READY)?;
        opened(event(&node, prefix, topic::TORQUE_READY), topic::TORQUE_READY)?;
        Ok(Self { states, telemetry, commands, command_service, sessions, replies, faults, node })
    }

    /// Whether a plant has subscribed to commands (it subscribes last, once it is up).
    pub fn plant_up(&self) -> bool {
        self.command_service.subscribers() > 0
    }
}

/// A state subscriber alone, for an observer of a run (a probe, a bench).
pub fn state_subscriber(node: &Node<Ipc>, prefix: &str) -> Result<Subscriber<StateSample>, PortError> {
    subscriber(node, prefix, topic::STATE, crate::MAX_BUFFER)
}

/// A telemetry subscriber alone, for a benchmark that reads the controller's step times.
pub fn telemetry_subscriber(node: &Node<Ipc>, prefix: &str) -> Result<Subscriber<Telemetry>, PortError> {
    subscriber(node, prefix, topic::TELEMETRY, crate::MAX_BUFFER)
}

/// A command publisher alone, for a benchmark that plays the plant and releases its peer.
pub fn command_publisher(node: &Node<Ipc>, prefix: &str) -> Result<Publisher<Command>, PortError> {
    port!(Commands::open(node, prefix)?.service.publisher_builder(), "command publisher")
}

/// The supervisor and controller a plant meets, played by one process: conformance's harness
/// and the driver's lifecycle tests. It offers sessions, sends commands, hears states and
/// answers them with torques, and can leave as a supervisor that died would.
pub struct FakePeers {
    pub states: Subscriber<StateSample>,
    pub sessions: Publisher<Session>,
    pub replies: Subscriber<SessionReply>,
    pub faults: Subscriber<PlantFault>,
    /// None once the supervisor has "gone" ([`FakePeers::supervisor_leaves`]).
    commands: Option<Publisher<Command>>,
    pub command_service: Commands,
    pub torques: Publisher<TorqueSample>,
    pub torque_ready: iceoryx2::port::notifier::Notifier<Ipc>,
    pub prefix: String,
    pub node: Node<Ipc>,
}

impl FakePeers {
    pub fn open(name: &str, prefix: &str, state_buffer: usize) -> Result<Self, PortError> {
        let node = opened(node(name), "node")?;
        let states = subscriber(&node, prefix, topic::STATE, state_buffer)?;
        let sessions = publisher(&node, prefix, topic::SESSION)?;
        let replies = subscriber(&node, prefix, topic::SESSION_REPLY, SESSION_BUFFER)?;
        let faults = fault_subscriber(&node, prefix)?;
        let command_service = Commands::open(&node, prefix)?;
        let commands = Some(port!(command_service.service.publisher_builder(), "command publisher")?);
        let torques = publisher(&node, prefix, topic::TORQUE)?;
        let torque_ready = port!(
            opened(event(&node, prefix, topic::TORQUE_READY), topic::TORQUE_READY)?.notifier_builder(),
            "torque-ready notifier"
        )?;
        opened(pubsub::<Telemetry>(&node, prefix, topic::TELEMETRY), topic::TELEMETRY)?;
        opened(event(&node, prefix, topic::STATE_READY), topic::STATE_READY)?;
        Ok(Self {
            states,
            sessions,
            replies,
            faults,
            commands,
            command_service,
            torques,
            torque_ready,
            prefix: prefix.to_owned(),
            node,
        })
    }

    /// Whether the plant has subscribed to commands (it subscribes last, once it is up).
    pub fn plant_up(&self) -> bool {
        self.command_service.subscribers() > 0
    }

    /// Drops the command publisher: to the plant, the supervisor has gone.
    pub fn supervisor_leaves(&mut self) {
        self.commands = None;
    }

    /// Sends a command (`command_kind`) for cycle `from_k` on; nothing once the supervisor
    /// has left.
    pub fn command(&self, kind: u32, case: u32, from_k: u64) -> Result<(), PortError> {
        match &self.commands {
            Some(commands) => {
                commands.send_copy(Command { kind, case, from_k }).map(|_| ()).map_err(|e| port_error("command")(&e))
            }
            None => Ok(()),
        }
    }

    /// Offers `session` and waits up to `timeout` for the reply to it, offering it again
    /// every [`SESSION_REOFFER`] as the supervisor does (the service keeps no history).
    pub fn offer(&self, session: Session, timeout: Duration) -> Result<SessionReply, String> {
        let by = Instant::now() + timeout;
        let mut offered: Option<Instant> = None;
        loop {
            if offered.is_none_or(|at| at.elapsed() >= SESSION_REOFFER) {
                self.sessions.send_copy(session).map_err(|e| format!("session: {e:?}"))?;
                offered = Some(Instant::now());
            }
            if let Ok(Some(r)) = self.replies.receive() {
                if r.session_id == session.session_id {
                    return Ok(*r);
                }
            }
            if Instant::now() > by {
                return Err(format!("no reply to the session within {} s", timeout.as_secs_f64()));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Answers state k with `tau` from `sender`, stamped `sent_ns`, without waking the plant.
    pub fn send_torque(&self, k: u64, sent_ns: u64, tau: [f64; 2], flags: u32, sender: u32) -> Result<(), PortError> {
        let torque = TorqueSample { k, sent_ns, tau, flags, sender };
        self.torques.send_copy(torque).map(|_| ()).map_err(|e| port_error("torque")(&e))
    }

    /// Wakes a plant that blocks on torques.
    pub fn wake_plant(&self) -> Result<(), PortError> {
        self.torque_ready.notify().map(|_| ()).map_err(|e| port_error("torque-ready")(&e))
    }

    /// Answers state k with `tau` from the primary, sent now, and wakes the plant.
    pub fn answer(&self, k: u64, tau: [f64; 2]) -> Result<(), PortError> {
        self.send_torque(k, crate::monotonic_ns(), tau, 0, crate::sender::PRIMARY)?;
        self.wake_plant()
    }
}

/// The plant and supervisor a controller meets, played by one process: the controller
/// conformance harness and `replay` of a law given by command. It publishes states and wakes
/// the controller, hears its torques and telemetry, and sends commands; it creates every
/// service a controller opens, with the contract's QoS.
pub struct FakePlant {
    pub states: Publisher<StateSample>,
    pub state_ready: Wake,
    pub torques: Subscriber<TorqueSample>,
    pub telemetry: Subscriber<Telemetry>,
    /// None once the supervisor has "gone" ([`FakePlant::supervisor_leaves`]).
    commands: Option<Publisher<Command>>,
    pub command_service: Commands,
    pub prefix: String,
    pub node: Node<Ipc>,
}

impl FakePlant {
    /// `buffer`: the torques and telemetry held between two reads.
    pub fn open(name: &str, prefix: &str, buffer: usize) -> Result<Self, PortError> {
        let node = opened(node(name), "node")?;
        let states = publisher(&node, prefix, topic::STATE)?;
        let state_ready = opened(Wake::new(&node, prefix, topic::STATE_READY, false), topic::STATE_READY)?;
        let torques = subscriber(&node, prefix, topic::TORQUE, buffer)?;
        let telemetry = subscriber(&node, prefix, topic::TELEMETRY, buffer)?;
        let command_service = Commands::open(&node, prefix)?;
        let commands = Some(port!(command_service.service.publisher_builder(), "command publisher")?);
        opened(event(&node, prefix, topic::TORQUE_READY), topic::TORQUE_READY)?;
        Ok(Self { states, state_ready, torques, telemetry, commands, command_service, prefix: prefix.to_owned(), node })
    }

    /// How many controllers have subscribed to commands (a controller subscribes last).
    pub fn controllers_up(&self) -> usize {
        self.command_service.subscribers()
    }

    /// Publishes a state and wakes a controller that blocks on states.
    pub fn publish(&self, state: StateSample) -> Result<(), PortError> {
        self.states.send_copy(state).map_err(|e| port_error("state")(&e))?;
        self.state_ready
            .notify()
            .map(|_| ())
            .map_err(|e| PortError { what: "state-ready".into(), detail: e.to_string() })
    }

    /// Sends a command; nothing once the supervisor has left.
    pub fn command(&self, kind: u32, case: u32, from_k: u64) -> Result<(), PortError> {
        match &self.commands {
            Some(commands) => {
                commands.send_copy(Command { kind, case, from_k }).map(|_| ()).map_err(|e| port_error("command")(&e))
            }
            None => Ok(()),
        }
    }

    /// Drops the command publisher: to the controller, the supervisor has gone.
    pub fn supervisor_leaves(&mut self) {
        self.commands = None;
    }
}

/// Ping-pong ports without the contract's QoS, sessions or events: the transport's own floor,
/// against which the bench sets the contract's round trip. They are here so that every
/// iceoryx2 port of the workspace is built in this crate.
pub mod bare {
    use super::{port_error, Ipc, Node, PortError, Publisher, Subscriber};
    use iceoryx2::prelude::*;

    /// This side's two ports: what it sends on, and what it receives on.
    pub type PingPong<Out, In> = (Publisher<Out>, Subscriber<In>);

    fn name(service: &str) -> Result<ServiceName, PortError> {
        service.try_into().map_err(|e| port_error(format!("service {service}"))(&e))
    }

    /// A publisher on `send` and a subscriber on `receive`, of one fixed-size payload each,
    /// with iceoryx2's default QoS.
    pub fn fixed<Out, In>(node: &Node<Ipc>, send: &str, receive: &str) -> Result<PingPong<Out, In>, PortError>
    where
        Out: ZeroCopySend + core::fmt::Debug + 'static,
        In: ZeroCopySend + core::fmt::Debug + 'static,
    {
        let out = node
            .service_builder(&name(send)?)
            .publish_subscribe::<Out>()
            .open_or_create()
            .map_err(|e| port_error(format!("service {send}"))(&e))?;
        let inbound = node
            .service_builder(&name(receive)?)
            .publish_subscribe::<In>()
            .open_or_create()
            .map_err(|e| port_error(format!("service {receive}"))(&e))?;
        Ok((
            out.publisher_builder().create().map_err(|e| port_error(format!("{send} publisher"))(&e))?,
            inbound.subscriber_builder().create().map_err(|e| port_error(format!("{receive} subscriber"))(&e))?,
        ))
    }

    /// The same for byte slices of `bytes` each way, loaned and written in place: one
    /// publisher and one subscriber per service, two samples buffered, no history.
    pub fn slices(
        node: &Node<Ipc>,
        send: &str,
        receive: &str,
        bytes: usize,
    ) -> Result<PingPong<[u8], [u8]>, PortError> {
        let service = |service: &str| {
            node.service_builder(&name(service)?)
                .publish_subscribe::<[u8]>()
                .max_publishers(1)
                .max_subscribers(1)
                .subscriber_max_buffer_size(2)
                .history_size(0)
                .open_or_create()
                .map_err(|e| port_error(format!("service {service}"))(&e))
        };
        let (out, inbound) = (service(send)?, service(receive)?);
        Ok((
            out.publisher_builder()
                .initial_max_slice_len(bytes)
                .create()
                .map_err(|e| port_error(format!("{send} publisher"))(&e))?,
            inbound
                .subscriber_builder()
                .buffer_size(2)
                .create()
                .map_err(|e| port_error(format!("{receive} subscriber"))(&e))?,
        ))
    }
}
